"""Which SSC voxels the lidar observed: the ``.occluded`` and ``.invalid`` masks, and the ``.bin`` input.

SemanticKITTI's semantics: a voxel is *observed* by a scan when one of its rays passes through the voxel
or ends in it. ``.occluded`` marks the voxels the current scan did not observe; ``.invalid`` those that
no scan the labels were built from observed (they are left out of the evaluation).

The approximation here, vectorised with numpy and chunked:

- rays are the segments from the sensor to each return of a scan (spurious and ego returns included,
  as a real pipeline cannot tell them apart; rays without a return observe nothing), clipped to a box;
  the cells a segment crosses are found exactly (`traversed_cells`: the cell it starts in, and the
  cell it enters at each crossing of a cell boundary plane, with no sorting), plus its return's cell;
- ``.occluded``: the current scan's rays, in its own velodyne frame, on the 0.2 m grid: exact;
- ``.invalid``: the rays of every *labelled* scan of the sequence (not the 4 scans between labelled
  frames: 5x cheaper, and a labelled scan every 0.5 s sees the same space within a voxel or two) are
  marked once per sequence on a world-aligned grid of 0.1 m cells (`ObservationGrid`); a label voxel
  counts as observed when one of its 8 half-size sub-voxel centres falls in a marked cell, or when the
  current scan observed it (so ``invalid`` is always a subset of ``occluded``). This part is the
  approximation: a ray that only clips a corner of a voxel may leave it invalid.
"""

from __future__ import annotations

from typing import Iterator, Tuple

import numpy as np

from tacocc.grid import GridSpec

OBSERVATION_CELL = 0.1  # metres: the world grid's cells (half a label voxel)
CHUNK_CELLS = 2_000_000  # cell crossings held at once while tracing


def _clip(origin: np.ndarray, ends: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Slab clipping of the segments origin -> ends (N, 3) to the box [lo, hi]:
    (unit directions (M, 3), t0 (M,), t1 (M,), segment ends inside the box (K, 3)) for the M that touch it."""
    d = ends - origin
    length = np.linalg.norm(d, axis=1)
    ok = length > 1e-6
    d, length = d[ok], length[ok]
    u = d / length[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_a = (lo - origin) / u
        t_b = (hi - origin) / u
    # an axis the ray runs parallel to: all of it inside the slab, or none of it
    par = np.abs(u) < 1e-12
    inside_slab = (origin >= lo) & (origin <= hi)
    t_near = np.where(par, np.where(inside_slab, -np.inf, np.inf), np.minimum(t_a, t_b)).max(1)
    t_far = np.where(par, np.where(inside_slab, np.inf, -np.inf), np.maximum(t_a, t_b)).min(1)
    t0 = np.maximum(t_near, 0.0)
    t1 = np.minimum(t_far, length)
    hit = t1 >= t0
    end_pts = ends[ok][np.all((ends[ok] >= lo) & (ends[ok] < hi), axis=1)]
    return u[hit], t0[hit], t1[hit], end_pts


def traversed_cells(
    origin: np.ndarray, ends: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell: np.ndarray
) -> Iterator[np.ndarray]:
    """Yield (M, 3) int64 chunks of the indices of the cells (size ``cell`` (3,), corner ``lo``) that the
    segments origin -> ends[i] (N, 3) pass through or end in, within the box [lo, hi]. Cells may repeat;
    indices on the box's far faces may fall just outside it (callers filter with the grid's shape)."""
    origin = np.asarray(origin, float)
    u, t0, t1, end_pts = _clip(origin, np.asarray(ends, float), lo, hi)
    yield np.floor((end_pts - lo) / cell).astype(np.int64)  # each return's own cell, as `.bin` voxelizes it
    g0 = (origin + u * t0[:, None] - lo) / cell  # continuous cell coordinates at entry and exit
    g1 = (origin + u * t1[:, None] - lo) / cell
    pos = u > 0
    # the start cell: on a boundary plane, the cell on the side the ray heads into
    yield np.where(pos | (u == 0), np.floor(g0), np.ceil(g0) - 1).astype(np.int64)
    for a in range(3):
        # crossings of integer planes m of axis a strictly after entry and up to exit
        first = np.where(pos[:, a], np.floor(g0[:, a]) + 1, np.ceil(g0[:, a]) - 1)
        count = np.where(pos[:, a], np.floor(g1[:, a]) - np.floor(g0[:, a]), np.ceil(g0[:, a]) - np.ceil(g1[:, a]))
        count = np.where(u[:, a] == 0, 0, count).astype(np.int64)
        step = np.where(pos[:, a], 1.0, -1.0)
        ends_idx = np.cumsum(count)
        starts = ends_idx - count
        lo_ray = 0
        while lo_ray < len(count):
            hi_ray = max(int(np.searchsorted(ends_idx, starts[lo_ray] + CHUNK_CELLS, side="right")), lo_ray + 1)
            c = count[lo_ray:hi_ray]
            ray = np.repeat(np.arange(lo_ray, hi_ray), c)
            k = np.arange(int(c.sum())) - np.repeat(starts[lo_ray:hi_ray] - starts[lo_ray], c)
            m = first[ray] + k * step[ray]  # the plane crossed, in cell units
            t = (lo[a] + m * cell[a] - origin[a]) / u[ray, a]
            g = (origin + u[ray] * t[:, None] - lo) / cell
            idx = np.floor(g).astype(np.int64)
            idx[:, a] = np.where(pos[ray, a], m, m - 1).astype(np.int64)  # the cell entered along axis a
            yield idx
            lo_ray = hi_ray


def observed_voxels(origin: np.ndarray, ends: np.ndarray, grid: GridSpec) -> np.ndarray:
    """(X, Y, Z) bool: the grid's voxels that the rays origin -> ends (N, 3), grid frame, observe."""
    seen = np.zeros(grid.num_voxels, bool)
    for idx in traversed_cells(origin, ends, grid.lower, grid.upper, grid.size):
        idx = idx[grid.contains_index(idx)]
        seen[np.ravel_multi_index(idx.T, grid.shape)] = True
    return seen.reshape(grid.shape)


def occupied_voxels(points: np.ndarray, grid: GridSpec) -> np.ndarray:
    """(X, Y, Z) bool: voxels holding at least one of the (N, >=3) points (the ``.bin`` input)."""
    idx = grid.world_to_index(points)
    idx = idx[grid.contains_index(idx)]
    occ = np.zeros(grid.num_voxels, bool)
    occ[np.ravel_multi_index(idx.T, grid.shape)] = True
    return occ.reshape(grid.shape)


class ObservationGrid:
    """A world-aligned boolean grid of 0.1 m cells over a box: where any marked scan's rays went."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, cell: float = OBSERVATION_CELL) -> None:
        self.lo = np.asarray(lo, float)
        self.cell = cell
        self.shape: Tuple[int, int, int] = tuple(int(n) for n in np.ceil((np.asarray(hi) - self.lo) / cell))  # type: ignore[assignment]
        self.hi = self.lo + np.asarray(self.shape) * cell
        self.seen = np.zeros(self.shape, bool)

    def _index(self, pts: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        idx = np.floor((pts - self.lo) / self.cell).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)
        return idx, ok

    def mark(self, origin: np.ndarray, ends: np.ndarray) -> None:
        """Mark the cells along the rays origin -> ends (N, 3), world frame."""
        flat = self.seen.reshape(-1)
        for idx in traversed_cells(origin, ends, self.lo, self.hi, np.full(3, self.cell)):
            ok = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)
            flat[np.ravel_multi_index(idx[ok].T, self.shape)] = True

    def observed(
        self, grid: GridSpec, grid_to_world: np.ndarray, slab: int = 16, upright_path: bool = True
    ) -> np.ndarray:
        """(X, Y, Z) bool: voxels of ``grid`` (posed by ``grid_to_world``, 4 x 4) with a sub-voxel centre
        in a marked cell. Works through ``slab`` x-layers of voxels at a time; a pose turned about z
        only takes a faster path with the same answer (``upright_path=False`` forces the general one)."""
        X, Y, Z = grid.shape
        half = grid.size / 2
        sub_y = grid.lower[1] + (np.arange(2 * Y) + 0.5) * half[1]
        sub_z = grid.lower[2] + (np.arange(2 * Z) + 0.5) * half[2]
        R, t = grid_to_world[:3, :3], grid_to_world[:3, 3]
        if upright_path and np.abs(R[2, :2]).max() < 1e-9 and np.abs(R[:2, 2]).max() < 1e-9 and R[2, 2] > 0:
            return self._observed_upright(grid, R, t, sub_y, sub_z)
        out = np.zeros(grid.shape, bool)
        for x0 in range(0, X, slab):
            x1 = min(X, x0 + slab)
            sub_x = grid.lower[0] + (np.arange(2 * x0, 2 * x1) + 0.5) * half[0]
            P = np.stack(np.meshgrid(sub_x, sub_y, sub_z, indexing="ij"), axis=-1).reshape(-1, 3)
            idx, ok = self._index(P @ R.T + t)
            hit = np.zeros(len(P), bool)
            hit[ok] = self.seen[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
            out[x0:x1] = hit.reshape(x1 - x0, 2, Y, 2, Z, 2).any(axis=(1, 3, 5))
        return out

    def _observed_upright(
        self, grid: GridSpec, R: np.ndarray, t: np.ndarray, sub_y: np.ndarray, sub_z: np.ndarray
    ) -> np.ndarray:
        """`observed` for a grid turned about z only (the ego drives on flat ground): a sub-voxel's cell
        is a BEV cell (from x, y) and a height cell (from z alone), so the lookup gathers whole cell
        columns once per BEV position instead of once per sub-voxel (10x faster)."""
        X, Y, Z = grid.shape
        sub_x = grid.lower[0] + (np.arange(2 * X) + 0.5) * grid.size[0] / 2
        gx, gy = np.meshgrid(sub_x, sub_y, indexing="ij")
        wx = R[0, 0] * gx + R[0, 1] * gy + t[0]
        wy = R[1, 0] * gx + R[1, 1] * gy + t[1]
        ix = np.floor((wx - self.lo[0]) / self.cell).astype(np.int64).ravel()
        iy = np.floor((wy - self.lo[1]) / self.cell).astype(np.int64).ravel()
        iz = np.floor((R[2, 2] * sub_z + t[2] - self.lo[2]) / self.cell).astype(np.int64)
        Sx, Sy, Sz = self.shape
        col_ok = (ix >= 0) & (ix < Sx) & (iy >= 0) & (iy < Sy)
        z_ok = (iz >= 0) & (iz < Sz)
        columns = np.zeros((len(ix), len(iz)), bool)
        cols = self.seen.reshape(Sx * Sy, Sz)[ix[col_ok] * Sy + iy[col_ok]]  # (C, Sz)
        columns[np.ix_(col_ok, z_ok)] = cols[:, iz[z_ok]]
        return columns.reshape(X, 2, Y, 2, Z, 2).any(axis=(1, 3, 5))
