"""Voxelize: points -> the occupied voxels of a grid with the features the lidar branch computes from them.

The features are those of ``tacocc.ops.voxelize.dynamic_voxelize``, bit for bit (tested): for C point
columns, the mean of each column, the offset of the mean x, y, z from the voxel centre, the point count;
the mean is a float64 sum in input order divided by the count, the offset a float64 difference, both
rounded to float32 once, as the torch function does. So the cache can hold the lidar branch's input
and the branch need not voxelize again. ``max_points`` caps the points a voxel averages (its first
ones in input order, as mmdet3d's hard voxelization); the lidar branch takes every point (no cap).

One sort of the linear voxel key (``compiled.sorted_order``) groups the voxels and keeps input order
inside each. The keys and the per-voxel sums run as numba loops (``voxel_keys``, ``voxel_means``) or
in numpy (``_voxel_means_numpy``): the same float64 sums in the same order, so the same features.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from tacocc.grid import GridSpec

from . import compiled as numba_switch
from .compiled import _jit, sorted_order

#: Feature columns after the C point means: the offset of the mean x, y, z from the voxel centre, the count.
EXTRA_VOXEL_FEATURES = 4


@dataclass(frozen=True)
class LidarVoxels:
    """The occupied voxels of ``grid``, ordered by (x, y, z) index.

    ``coords`` (V, 3) int32 voxel indices; ``counts`` (V,) int32 points averaged into the voxel (at most
    ``max_points`` when capped); ``num_points`` (V,) int32 points that fell in it before the cap;
    ``features`` (V, C + 4) float32: the mean of the ``counts`` points' C columns (x, y, z, intensity,
    time_lag), the mean x, y, z minus the voxel centre, and ``counts`` (``dynamic_voxelize``'s columns).
    """

    coords: np.ndarray
    counts: np.ndarray
    num_points: np.ndarray
    features: np.ndarray
    grid: GridSpec


def voxelize(
    points: np.ndarray, grid: GridSpec, max_points: Optional[int] = None, compiled: Optional[bool] = None
) -> LidarVoxels:
    """(N, C >= 3) points in the grid's frame -> ``LidarVoxels`` on ``grid``.

    Points outside the grid (or not finite) are ignored; the range test and the indices are
    ``GridSpec.contains_points`` / ``world_to_index`` in float64. Without ``max_points`` every point
    counts, and the features equal ``dynamic_voxelize``'s on the same float32 points. With it, a voxel
    averages its first ``max_points`` points in input order (the keyframe's points come first after
    ``aggregate_sweeps``, so the freshest returns win); the result depends on nothing but the input.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"voxelize: points must have shape (N, >=3), got {pts.shape}")
    if max_points is not None and max_points < 1:
        raise ValueError(f"voxelize: max_points must be >= 1 or None, got {max_points}")
    cap = np.iinfo(np.int64).max if max_points is None else int(max_points)
    lower, upper, size, shape = grid.lower, grid.upper, grid.size, grid.shape
    C = pts.shape[1]
    if numba_switch.AVAILABLE if compiled is None else compiled:
        keys, rows = voxel_keys(pts, lower, upper, size, shape)
        if len(keys) == 0:
            return _no_voxels(C, grid)
        order, keys = sorted_order(keys, True)
        uk, counts, num_points, means = voxel_means(keys, order, rows, pts, cap)
        coords, features = voxel_features(uk, counts, means, lower, size, shape)
        return LidarVoxels(coords, counts.astype(np.int32), num_points.astype(np.int32), features, grid)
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
    uk, counts, num_points, means = _voxel_means_numpy(keys, rows_in[order], cols, pts, cap)
    return _voxels(uk, counts, num_points, means, grid)


def _no_voxels(num_columns: int, grid: GridSpec) -> LidarVoxels:
    empty = np.zeros(0, np.int32)
    features = np.zeros((0, num_columns + EXTRA_VOXEL_FEATURES), np.float32)
    return LidarVoxels(np.zeros((0, 3), np.int32), empty, empty.copy(), features, grid)


def _voxels(
    keys: np.ndarray, counts: np.ndarray, num_points: np.ndarray, means: np.ndarray, grid: GridSpec
) -> LidarVoxels:
    """Sorted unique keys and float64 means -> ``LidarVoxels`` with ``dynamic_voxelize``'s columns: the
    centre is ``lower + (index + 0.5) * size`` and the offset ``mean - centre``, in float64, then float32."""
    _, Y, Z = grid.shape
    coords = np.stack([keys // (Y * Z), (keys // Z) % Y, keys % Z], axis=1)
    centre = grid.lower + (coords.astype(np.float64) + 0.5) * grid.size
    V, C = means.shape
    features = np.empty((V, C + EXTRA_VOXEL_FEATURES), np.float32)
    features[:, :C] = means
    features[:, C : C + 3] = means[:, :3] - centre
    features[:, C + 3] = counts
    return LidarVoxels(coords.astype(np.int32), counts.astype(np.int32), num_points.astype(np.int32), features, grid)


def _voxel_means_numpy(keys: np.ndarray, rows: np.ndarray, cols: list, pts: np.ndarray, max_points: int):
    """numpy twin of ``voxel_means``: sorted keys (N,), their input rows (N,), the float64
    x, y, z columns and the points -> (unique keys, counts, num_points, float64 means)."""
    C = pts.shape[1]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    num_points = np.diff(np.r_[starts, len(keys)])
    counts = np.minimum(num_points, max_points)
    voxel_of = np.repeat(np.arange(len(starts)), counts)
    if len(voxel_of) < len(rows):  # drop the points beyond each full voxel's first max_points
        full = np.flatnonzero(num_points > max_points)
        extra = num_points[full] - max_points
        first_extra = np.repeat(starts[full] + max_points - np.cumsum(extra) + extra, extra)
        used = np.ones(len(rows), bool)
        used[first_extra + np.arange(len(first_extra))] = False
        rows = rows[used]
    means = np.empty((len(starts), C), dtype=np.float64)
    for c in range(C):  # bincount sums in float64, in input order, several times faster than np.add.at
        # gathered column by column from contiguous float64 columns: no (N, C) row gather, no strided copy
        column = cols[c] if c < 3 else pts[:, c].astype(np.float64)
        means[:, c] = np.bincount(voxel_of, weights=np.take(column, rows), minlength=len(starts)) / counts
    return keys[starts], counts, num_points, means


@_jit
def _voxel_means_loop(keys, order, rows, points, max_points):
    n = keys.shape[0]
    C = points.shape[1]
    v = 0
    for i in range(n):
        if i == 0 or keys[i] != keys[i - 1]:
            v += 1
    uk = np.empty(v, np.int64)
    voxel_of = np.empty(n, np.int64)  # the voxel of each point, in input order
    j = -1
    for i in range(n):
        if i == 0 or keys[i] != keys[i - 1]:
            j += 1
            uk[j] = keys[i]
        voxel_of[order[i]] = j
    # summed in input order, which the stable sort keeps inside each voxel: the points are read in
    # their own order (not gathered row by row in the sorted one, twice as slow), the same sums
    sums = np.zeros((v, C), np.float64)
    counts = np.zeros(v, np.int64)
    num_points = np.zeros(v, np.int64)
    for t in range(n):
        j = voxel_of[t]
        num_points[j] += 1
        if counts[j] < max_points:
            counts[j] += 1
            row = rows[t]
            for c in range(C):
                sums[j, c] += np.float64(points[row, c])
    for j in range(v):
        for c in range(C):
            sums[j, c] /= counts[j]
    return uk, counts, num_points, sums


def voxel_means(keys: np.ndarray, order: np.ndarray, rows: np.ndarray, points: np.ndarray, max_points: int):
    """The grouping step of ``voxelize``: ``keys`` (N,) int64 sorted, ``order`` (N,) the stable sort's
    order (sorted position -> input index), ``rows`` (N,) the row in ``points`` (N_in, C) of each input
    index -> (unique keys (V,), counts (V,), num_points (V,), means (V, C) float64): each voxel's mean
    of its first ``max_points`` points in input order, summed in float64 in input order as the numpy
    path's ``bincount`` and ``dynamic_voxelize``'s ``index_add_`` sum them."""
    return _voxel_means_loop(
        np.ascontiguousarray(keys, dtype=np.int64),
        np.ascontiguousarray(order, dtype=np.int64),
        np.ascontiguousarray(rows, dtype=np.int64),
        np.ascontiguousarray(points),
        int(max_points),
    )


@_jit
def _voxel_features_loop(keys, counts, means, lower, size, Y, Z):
    V, C = means.shape
    coords = np.empty((V, 3), np.int32)
    features = np.empty((V, C + EXTRA_VOXEL_FEATURES), np.float32)
    for j in range(V):
        k = keys[j]
        c0, c1, c2 = k // (Y * Z), (k // Z) % Y, k % Z
        coords[j, 0], coords[j, 1], coords[j, 2] = c0, c1, c2
        for c in range(C):
            features[j, c] = means[j, c]
        features[j, C] = means[j, 0] - (lower[0] + (np.float64(c0) + 0.5) * size[0])
        features[j, C + 1] = means[j, 1] - (lower[1] + (np.float64(c1) + 0.5) * size[1])
        features[j, C + 2] = means[j, 2] - (lower[2] + (np.float64(c2) + 0.5) * size[2])
        features[j, C + 3] = counts[j]
    return coords, features


def voxel_features(
    keys: np.ndarray, counts: np.ndarray, means: np.ndarray, lower, size, shape: Tuple[int, int, int]
) -> Tuple[np.ndarray, np.ndarray]:
    """``_voxels``' columns as one loop: sorted unique keys (V,), counts (V,) and float64 means (V, C) ->
    (V, 3) int32 coords and (V, C + 4) float32 features, by the same float64 arithmetic (so the same
    values; about 7x faster than the whole-array steps, which make five temporaries of V rows)."""
    f64 = lambda v: np.ascontiguousarray(v, dtype=np.float64)  # noqa: E731
    return _voxel_features_loop(
        np.ascontiguousarray(keys, dtype=np.int64),
        np.ascontiguousarray(counts, dtype=np.int64),
        f64(means),
        f64(lower),
        f64(size),
        int(shape[1]),
        int(shape[2]),
    )


@_jit
def _voxel_keys(points, lower, upper, size, shape):
    # the bounds and sizes in locals, the three axes written out: the loop then reads the points only
    n = points.shape[0]
    keys = np.empty(n, np.int64)
    rows = np.empty(n, np.int64)
    l0, l1, l2 = lower[0], lower[1], lower[2]
    u0, u1, u2 = upper[0], upper[1], upper[2]
    s0, s1, s2 = size[0], size[1], size[2]
    n0, n1, n2 = shape[0], shape[1], shape[2]
    m = 0
    for i in range(n):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        if x >= l0 and x < u0 and y >= l1 and y < u1 and z >= l2 and z < u2:
            key = min(int((x - l0) / s0), n0 - 1)
            key = key * n1 + min(int((y - l1) / s1), n1 - 1)
            keys[m] = key * n2 + min(int((z - l2) / s2), n2 - 1)
            rows[m] = i
            m += 1
    return keys[:m], rows[:m]


def voxel_keys(
    points: np.ndarray, lower: np.ndarray, upper: np.ndarray, size: np.ndarray, shape: Tuple[int, int, int]
) -> Tuple[np.ndarray, np.ndarray]:
    """``voxelize``'s keys: for the (N, >=3) points inside ``[lower, upper)``, (M,) int64 linear voxel
    indices (x major) and (M,) their rows, by the same float64 arithmetic."""
    f64 = lambda v: np.ascontiguousarray(v, dtype=np.float64)  # noqa: E731
    return _voxel_keys(points, f64(lower), f64(upper), f64(size), np.asarray(shape, dtype=np.int64))
