"""SemanticKITTI SSC labels from the world: the 256 x 256 x 32 grid at 0.2 m, raw ids per voxel.

As the nuScenes layout's labels.py does for its grid: surfaces are sampled densely, a voxel takes the raw id of the
highest-priority sample in it (small things over large, things over stuff), and the solids that
``fill`` selects are filled from analytic inside tests (solids.py's `fill_solid`).

The 0.2 m voxels need denser samples than nuScenes' 0.5 m ones (every 0.1 m here, half a voxel, so
that no voxel a surface crosses goes without one). Sampling a whole street that densely would cost
millions of points, so the static mesh is first cut into triangles of at most 4 m (midpoint
subdivision) and only those that touch the region the sequence's label grids cover are sampled.
"""

from __future__ import annotations

from typing import List, Tuple

import numpy as np

from tacocc.geometry import invert_transform
from tacocc.grid import GridSpec

from ..meshes import Mesh, sample_surface
from ..solids import fill_solid
from ..world import Solid
from .world import KittiWorld

# Low to high: the later a raw id, the more it wins a shared voxel (as labels.PRIORITY_ORDER).
PRIORITY_ORDER: Tuple[int, ...] = (
    40,
    44,
    72,
    48,  # road, parking, terrain, sidewalk
    70,
    50,
    71,
    80,
    81,  # vegetation, building, trunk, pole, traffic-sign
    20,
    13,
    18,
    10,
    15,
    32,
    11,
    31,  # other-vehicle, bus, truck, car, motorcycle(ist), bicycle / bicyclist
    51,
    99,
    30,  # fence (barriers), other-object (cones), person
)
_RANK = np.zeros(256, np.int64)
_RAW_OF_RANK = np.zeros(len(PRIORITY_ORDER) + 1, np.uint16)
for _rank, _raw in enumerate(PRIORITY_ORDER):
    _RANK[_raw] = _rank + 1
    _RAW_OF_RANK[_rank + 1] = _raw

SURFACE_SPACING = 0.1  # metres between surface samples (half a voxel)
SUBDIVIDE_EDGE = 4.0  # metres: the longest triangle edge kept before sampling
AGENT_RANGE = 40.0  # metres beyond the grid's farthest corner: agents further away are not sampled


def region_of(grid: GridSpec, velo_to_world: List[np.ndarray], margin: float = 0.5) -> Tuple[np.ndarray, np.ndarray]:
    """World-frame axis-aligned box (lo (3,), hi (3,)) around the grid at every given pose."""
    corners = np.array(
        [[x, y, z] for x in grid.pc_range[0::3] for y in grid.pc_range[1::3] for z in grid.pc_range[2::3]]
    )
    pts = np.concatenate([corners @ T[:3, :3].T + T[:3, 3] for T in velo_to_world])
    return pts.min(0) - margin, pts.max(0) + margin


def subdivide_in_region(mesh: Mesh, lo: np.ndarray, hi: np.ndarray, max_edge: float = SUBDIVIDE_EDGE) -> Mesh:
    """The triangles of ``mesh`` that touch the box [lo, hi], cut by midpoint subdivision (each long
    triangle into 4) until no edge exceeds ``max_edge``; a triangle soup with the same attributes."""
    tri = mesh.vertices[mesh.triangles]  # (T, 3, 3)
    attrs = [mesh.tri_class, mesh.tri_albedo, mesh.tri_instance]

    def touching(t: np.ndarray) -> np.ndarray:
        return np.all((t.min(1) <= hi) & (t.max(1) >= lo), axis=1)

    keep = touching(tri)
    tri, attrs = tri[keep], [a[keep] for a in attrs]
    while len(tri):
        edges = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)  # (T, 3)
        big = edges.max(1) > max_edge
        if not big.any():
            break
        a, b, c = tri[big, 0], tri[big, 1], tri[big, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        # corner triangles keep the winding of their parent; so does the middle one (ab, bc, ca)
        children = np.concatenate([np.stack(v, 1) for v in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
        child_attrs = [np.concatenate([x[big]] * 4) for x in attrs]
        tri = np.concatenate([tri[~big], children])
        attrs = [np.concatenate([x[~big], y]) for x, y in zip(attrs, child_attrs)]
        keep = touching(tri)
        tri, attrs = tri[keep], [x[keep] for x in attrs]
    n = len(tri)
    return Mesh(tri.reshape(-1, 3), np.arange(3 * n, dtype=np.int64).reshape(n, 3), *attrs)


class KittiLabeler:
    """Samples a sequence's surfaces once; `labels(t, velo_to_world)` voxelizes one labelled frame.

    ``region`` is the world box the sequence's label grids cover (`region_of`): static surfaces
    outside it are never sampled.
    """

    def __init__(self, kw: KittiWorld, grid: GridSpec, fill: str, region: Tuple[np.ndarray, np.ndarray]) -> None:
        self.kw, self.grid, self.fill = kw, grid, fill
        lo, hi = region
        local = subdivide_in_region(kw.static_mesh, lo, hi)
        pts, raw, _ = sample_surface(local, SURFACE_SPACING)
        inside = np.all((pts >= lo) & (pts <= hi), axis=1)
        self.static_pts, self.static_raw = pts[inside], raw[inside]
        self.agent_samples = [sample_surface(m, SURFACE_SPACING * 0.75)[:2] for m in kw.agent_meshes]
        self.reach = float(np.linalg.norm(grid.upper[:2] - grid.lower[:2])) + AGENT_RANGE

    def _solids_at(self, t: float) -> List[Solid]:
        if self.fill == "none":
            return []
        static = [s for s in self.kw.solids if self.fill == "all" or s.group == "object"]
        return static + self.kw.agent_solids(t)

    def labels(self, t: float, velo_to_world: np.ndarray) -> np.ndarray:
        """(256, 256, 32) uint16 raw SemanticKITTI ids of the grid in the velodyne frame at time t."""
        g2v = invert_transform(velo_to_world)
        origin = velo_to_world[:3, 3]
        pts, raw = [self.static_pts], [self.static_raw]
        for a, (p, c) in zip(self.kw.world.agents, self.agent_samples):
            T = a.pose(t)
            if np.hypot(*(T[:2, 3] - origin[:2])) > self.reach:
                continue
            pts.append(p @ T[:3, :3].T + T[:3, 3])
            raw.append(c)
        P = np.concatenate(pts) @ g2v[:3, :3].T + g2v[:3, 3]
        K = np.concatenate(raw)
        idx = self.grid.world_to_index(P)
        inside = self.grid.contains_index(idx)
        lin = [np.ravel_multi_index(idx[inside].T, self.grid.shape)]
        rank = [_RANK[K[inside]]]
        for s in self._solids_at(t):
            li = fill_solid(s, g2v, self.grid)
            if len(li):
                lin.append(li)
                rank.append(np.full(len(li), _RANK[s.cls]))
        return resolve(np.concatenate(lin), np.concatenate(rank), self.grid.shape)


def resolve(lin: np.ndarray, rank: np.ndarray, shape: Tuple[int, int, int]) -> np.ndarray:
    """(M,) flat voxel indices and priority ranks -> dense (X, Y, Z) uint16 raw ids, highest rank wins."""
    if (rank == 0).any():
        raise ValueError("a sample or solid carries a raw id outside PRIORITY_ORDER")
    dense = np.zeros(int(np.prod(shape)), np.uint16)
    if not len(lin):
        return dense.reshape(shape)
    key = np.unique(lin * 32 + rank)
    vox, r = key // 32, key % 32
    last = np.r_[vox[1:] != vox[:-1], True]
    dense[vox[last]] = _RAW_OF_RANK[r[last]]
    return dense.reshape(shape)
