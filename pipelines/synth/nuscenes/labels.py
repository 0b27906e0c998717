"""SurroundOcc-style occupancy labels from the world: surfaces voxelized, solid interiors filled.

Surfaces are sampled densely (every ~0.2 m); a voxel takes the class of the highest-priority sample in
it, where small targets outrank large ones and things outrank stuff, so that a cone standing on the
road stays a cone. Interiors come from analytic inside tests on voxel centres (7x faster than
trimesh's ``contains`` here with the same result), for the solids the fill mode selects.
"""

from __future__ import annotations

from typing import List, Tuple

import numpy as np

from tacocc.classes import CLASS_INDEX as C
from tacocc.geometry import invert_transform
from tacocc.grid import GridSpec

from ..meshes import sample_surface
from ..solids import fill_solid
from ..world import Solid, World

# Low to high: the later a class, the more it wins a shared voxel.
PRIORITY_ORDER = (
    "driveable_surface",
    "other_flat",
    "terrain",
    "sidewalk",
    "vegetation",
    "manmade",
    "trailer",
    "bus",
    "truck",
    "construction_vehicle",
    "car",
    "motorcycle",
    "bicycle",
    "barrier",
    "traffic_cone",
    "pedestrian",
)
_PRIORITY = np.zeros(256, np.int64)
for _rank, _name in enumerate(PRIORITY_ORDER):
    _PRIORITY[C[_name]] = _rank + 1
_CLASS_OF_RANK = np.zeros(len(PRIORITY_ORDER) + 1, np.uint8)
for _rank, _name in enumerate(PRIORITY_ORDER):
    _CLASS_OF_RANK[_rank + 1] = C[_name]

SURFACE_SPACING = 0.2


class LabelVoxelizer:
    """Precomputes surface samples of a world once; `labels(t, lidar_to_global)` voxelizes a keyframe."""

    def __init__(self, world: World, grid: GridSpec, fill: str) -> None:
        self.world, self.grid, self.fill = world, grid, fill
        self.static_pts, self.static_cls, _ = sample_surface(world.static_mesh, SURFACE_SPACING)
        self.agent_samples = [sample_surface(a.mesh, SURFACE_SPACING * 0.75)[:2] for a in world.agents]

    def _solids_at(self, t: float) -> List[Solid]:
        if self.fill == "none":
            return []
        out = [s for s in self.world.solids if self.fill == "all" or s.group == "object"]
        for a in self.world.agents:
            T = a.pose(t)
            for p in a.parts:
                out.append(Solid(p.kind, T[:3, :3] @ p.center + T[:3, 3], p.size, a.yaw + p.yaw, p.cls, p.group))
        return out

    def labels(self, t: float, lidar_to_global: np.ndarray) -> np.ndarray:
        """(X, Y, Z) uint8 labels of the grid in the lidar frame at time t."""
        g2l = invert_transform(lidar_to_global)
        pts = [self.static_pts]
        cls = [self.static_cls]
        for a, (p, c) in zip(self.world.agents, self.agent_samples):
            T = a.pose(t)
            pts.append(p @ T[:3, :3].T + T[:3, 3])
            cls.append(c)
        P = np.concatenate(pts)
        K = np.concatenate(cls)
        P = P @ g2l[:3, :3].T + g2l[:3, 3]
        idx = self.grid.world_to_index(P)
        inside = self.grid.contains_index(idx)
        lin = [np.ravel_multi_index(idx[inside].T, self.grid.shape)]
        rank = [_PRIORITY[K[inside]]]
        for s in self._solids_at(t):
            li = fill_solid(s, g2l, self.grid)
            if len(li):
                lin.append(li)
                rank.append(np.full(len(li), _PRIORITY[s.cls]))
        return _resolve(np.concatenate(lin), np.concatenate(rank), self.grid.shape)


def _resolve(lin: np.ndarray, rank: np.ndarray, shape: Tuple[int, int, int]) -> np.ndarray:
    """Highest rank per voxel -> dense class labels."""
    key = np.unique(lin * 32 + rank)
    vox, r = key // 32, key % 32
    last = np.r_[vox[1:] != vox[:-1], True]
    dense = np.zeros(int(np.prod(shape)), np.uint8)
    dense[vox[last]] = _CLASS_OF_RANK[r[last]]
    return dense.reshape(shape)
