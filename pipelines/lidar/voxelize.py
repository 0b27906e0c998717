"""Voxelize: points -> the occupied voxels of the lidar grid with the mean of at most
``max_points_per_voxel`` points each.

One sort of the linear voxel key (``compiled.sorted_order``) groups the voxels and keeps input order
inside each. The keys and the per-voxel means run as numba loops (``voxel_keys``, ``voxel_means``) or
in numpy (``_voxel_means_numpy``): the same float64 sums in the same order, so the same features.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from tacocc.grid import GridSpec

from . import compiled as numba_switch
from .compiled import _jit, sorted_order
from .config import LidarConfig


@dataclass(frozen=True)
class LidarVoxels:
    """The occupied voxels of ``grid``, ordered by (x, y, z) index.

    ``coords`` (V, 3) int32 voxel indices; ``counts`` (V,) int32 points averaged into the voxel (at most
    ``max_points_per_voxel``); ``num_points`` (V,) int32 points that fell in it before the cap;
    ``features`` (V, C) float32 the mean of the ``counts`` points' columns (x, y, z, intensity, time_lag).
    """

    coords: np.ndarray
    counts: np.ndarray
    num_points: np.ndarray
    features: np.ndarray
    grid: GridSpec


def voxelize(points: np.ndarray, cfg: LidarConfig = LidarConfig(), compiled: Optional[bool] = None) -> LidarVoxels:
    """(N, C >= 3) points in the keyframe lidar frame -> ``LidarVoxels`` on ``cfg.lidar_grid``.

    Points outside the grid (or not finite) are ignored. A voxel averages its first
    ``cfg.max_points_per_voxel`` points in input order (the keyframe's points come first after
    ``aggregate_sweeps``, so the freshest returns win), as mmdet3d's hard voxelization keeps the first
    ones; the result does not depend on anything but the input. One sort of the linear voxel key with the
    row index packed into its low bits (``compiled.sorted_order``) groups the voxels and keeps input
    order inside each; sums are float64 ``bincount``s.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"voxelize: points must have shape (N, >=3), got {pts.shape}")
    grid = cfg.lidar_grid
    lower, upper, size, shape = grid.lower, grid.upper, grid.size, grid.shape
    C = pts.shape[1]
    if numba_switch.AVAILABLE if compiled is None else compiled:
        keys, rows = voxel_keys(pts, lower, upper, size, shape)
        if len(keys) == 0:
            return _no_voxels(C, grid)
        order, keys = sorted_order(keys, True)
        uk, counts, num_points, features = voxel_means(keys, rows[order], pts, cfg.max_points_per_voxel)
        return _voxels(uk, counts, num_points, features, grid)
    cols = [pts[:, a].astype(np.float64) for a in range(3)]
    # GridSpec.contains_points' half-open test; NaN compares False, so non-finite points drop out too.
    inside = (cols[0] >= lower[0]) & (cols[0] < upper[0])
    for a in (1, 2):
        inside &= (cols[a] >= lower[a]) & (cols[a] < upper[a])
    rows_in = np.flatnonzero(inside)
    if len(rows_in) == 0:
        return _no_voxels(C, grid)
    every = len(rows_in) == len(pts)  # the usual case after denoise: no gather needed
    keys = np.zeros(len(rows_in), np.int64)
    for a in range(3):
        # GridSpec.world_to_index's arithmetic (the offsets are >= 0 here, so truncation is its floor);
        # clipped because a point a hair below the upper bound may round up to the next index.
        index = ((cols[a] if every else cols[a][rows_in]) - lower[a]) / size[a]
        keys *= shape[a]
        keys += np.minimum(index.astype(np.int64), shape[a] - 1)
    order, keys = sorted_order(keys, False)  # stable: within a voxel, input order is kept
    uk, counts, num_points, features = _voxel_means_numpy(keys, rows_in[order], cols, pts, cfg.max_points_per_voxel)
    return _voxels(uk, counts, num_points, features, grid)


def _no_voxels(num_columns: int, grid: GridSpec) -> LidarVoxels:
    empty = np.zeros(0, np.int32)
    return LidarVoxels(np.zeros((0, 3), np.int32), empty, empty.copy(), np.zeros((0, num_columns), np.float32), grid)


def _voxels(
    keys: np.ndarray, counts: np.ndarray, num_points: np.ndarray, features: np.ndarray, grid: GridSpec
) -> LidarVoxels:
    _, Y, Z = grid.shape
    coords = np.stack([keys // (Y * Z), (keys // Z) % Y, keys % Z], axis=1).astype(np.int32)
    return LidarVoxels(coords, counts.astype(np.int32), num_points.astype(np.int32), features, grid)


def _voxel_means_numpy(keys: np.ndarray, rows: np.ndarray, cols: list, pts: np.ndarray, max_points: int):
    """numpy twin of ``voxel_means``: sorted keys (N,), their input rows (N,), the float64
    x, y, z columns and the points -> (unique keys, counts, num_points, features)."""
    C = pts.shape[1]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    num_points = np.diff(np.r_[starts, len(keys)])
    counts = np.minimum(num_points, max_points)
    voxel_of = np.repeat(np.arange(len(starts)), counts)
    if len(voxel_of) < len(rows):  # drop the points beyond each full voxel's first max_points_per_voxel
        full = np.flatnonzero(num_points > max_points)
        extra = num_points[full] - max_points
        first_extra = np.repeat(starts[full] + max_points - np.cumsum(extra) + extra, extra)
        used = np.ones(len(rows), bool)
        used[first_extra + np.arange(len(first_extra))] = False
        rows = rows[used]
    features = np.empty((len(starts), C), dtype=np.float32)
    for c in range(C):  # bincount sums in float64, in input order, several times faster than np.add.at
        # gathered column by column from contiguous float64 columns: no (N, C) row gather, no strided copy
        column = cols[c] if c < 3 else pts[:, c].astype(np.float64)
        features[:, c] = np.bincount(voxel_of, weights=np.take(column, rows), minlength=len(starts)) / counts
    return keys[starts], counts, num_points, features


@_jit
def _voxel_means_loop(keys, rows, points, max_points):
    """Sorted voxel keys (N,) and the input rows in that order -> per voxel: its key, counts (capped),
    num_points and the float64 sums of its first ``max_points`` rows of ``points`` divided by the count."""
    n = keys.shape[0]
    C = points.shape[1]
    v = 0
    for i in range(n):
        if i == 0 or keys[i] != keys[i - 1]:
            v += 1
    uk = np.empty(v, np.int64)
    counts = np.empty(v, np.int64)
    num_points = np.empty(v, np.int64)
    features = np.empty((v, C), np.float32)
    acc = np.empty(C, np.float64)
    j = -1
    i = 0
    while i < n:
        j += 1
        key = keys[i]
        e = i
        while e < n and keys[e] == key:
            e += 1
        used = min(e - i, max_points)
        acc[:] = 0.0
        for t in range(i, i + used):
            row = rows[t]
            for c in range(C):
                acc[c] += np.float64(points[row, c])
        for c in range(C):
            features[j, c] = acc[c] / used
        uk[j] = key
        counts[j] = used
        num_points[j] = e - i
        i = e
    return uk, counts, num_points, features


def voxel_means(keys: np.ndarray, rows: np.ndarray, points: np.ndarray, max_points: int):
    """The grouping step of ``voxelize`` from sorted keys: ``keys`` (N,) int64 sorted, ``rows`` (N,)
    the row of each in ``points`` (N_in, C) -> (unique keys (V,), counts (V,), num_points
    (V,), features (V, C) float32): each voxel's mean of its first ``max_points`` rows, summed in float64
    in input order as the numpy path's ``bincount`` sums them."""
    return _voxel_means_loop(
        np.ascontiguousarray(keys, dtype=np.int64),
        np.ascontiguousarray(rows, dtype=np.int64),
        np.ascontiguousarray(points),
        int(max_points),
    )


@_jit
def _voxel_keys(points, lower, upper, size, shape):
    n = points.shape[0]
    keys = np.empty(n, np.int64)
    rows = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        key = 0
        inside = True
        for a in range(3):
            v = np.float64(points[i, a])
            if not (v >= lower[a] and v < upper[a]):
                inside = False
                break
            key = key * shape[a] + min(int((v - lower[a]) / size[a]), shape[a] - 1)
        if inside:
            keys[m] = key
            rows[m] = i
            m += 1
    return keys[:m].copy(), rows[:m].copy()


def voxel_keys(
    points: np.ndarray, lower: np.ndarray, upper: np.ndarray, size: np.ndarray, shape: Tuple[int, int, int]
) -> Tuple[np.ndarray, np.ndarray]:
    """``voxelize``'s keys: for the (N, >=3) points inside ``[lower, upper)``, (M,) int64 linear voxel
    indices (x major) and (M,) their rows, by the same float64 arithmetic."""
    f64 = lambda v: np.ascontiguousarray(v, dtype=np.float64)  # noqa: E731
    return _voxel_keys(points, f64(lower), f64(upper), f64(size), np.asarray(shape, dtype=np.int64))
