"""Compiled loops (numba) for the lidar stages of prep, each the twin of a numpy reference.

The numpy code in ``tacocc_prep.lidar_denoise`` and ``tacocc_prep.lidar`` works in whole-array steps, which
leaves costs it cannot avoid: a comparison sort (``np.sort`` of 300,000 keys: 12-17 ms, twice per
keyframe), a temporary array per arithmetic step, libm's scalar ``arctan2`` (12 ms per 300,000 float32
angles) and, in the outlier search, arrays of every candidate pair where a loop could stop at the
``k``-th neighbour. The kernels here are those loops:

- ``screen_points``: steps 1-4 of the denoiser (non-finite, too close, ego, out of range) in one pass;
- ``gather_candidates``, ``spherical_keys`` (angles by ``fast_atan2``), ``radix_sorted_order`` and
  ``isolated_sorted``: the "spherical" outlier search, each point stopping at its ``k``-th neighbour;
- ``voxel_keys`` and ``voxel_means``: voxelization's keys and per-voxel means;
- ``sky_usable`` and ``sky_pixels``: the sky mask's evidence (the returns above the horizon line, less
  those the keyframe sees through, projected into every camera).

Each returns exactly what its numpy twin returns: a stable sort has one answer; the tests and the
outlier counts use the same float64 arithmetic in the same order; the search's decisions are exact
whatever the sort order and the angles' last bits (their bounds carry slack); the voxel means add the
same float64 values in the same order. ``tests/pipelines/test_lidar_kernels.py`` compares them, and
``tests/pipelines/test_lidar.py`` runs its denoise and voxelize tests on both.
``benchmarks/bench_lidar.py`` measures both: denoise 49.5 against 92.7 ms and voxelize 32.9 against 53.5 ms
per synthetic keyframe (medians of 16, in the same pass).

numba is a dependency of the ``prep`` extra. Where it does not import (a Python it has no wheel for),
or with ``TACOCC_NUMBA=0`` in the environment (read at import; spawned prep workers inherit it),
``AVAILABLE`` is False and the callers take the numpy path: the same results, slower.
Compiled code is cached beside this file (``cache=True``; numba falls back to a per-user cache
directory where that is read-only): the first run compiles for about 10 s, later processes load the
cache, which with numba's import costs about 1 s per process (a prep worker pays it once).
"""

from __future__ import annotations

import math
import os
from typing import Tuple

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is in the prep extra; this keeps the numpy path usable
    numba = None

AVAILABLE = numba is not None and os.environ.get("TACOCC_NUMBA", "1") != "0"

_MAX_DIGIT_BITS = 12  # radix digits of at most 4096 buckets: their counts fit in L1


def _jit(fn):
    if numba is None:
        return fn
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # "no locator available": neither this folder nor a user cache is writable
        return numba.njit(cache=False, nogil=True)(fn)  # compiled in every process instead


@_jit
def _radix_order(keys: np.ndarray, max_digit_bits: int) -> Tuple[np.ndarray, np.ndarray]:
    n = keys.shape[0]
    if n < 2:
        return np.arange(n), keys.copy()
    index_bits = 1
    while (1 << index_bits) < n:
        index_bits += 1
    top = keys.max()
    key_bits = 1
    while key_bits < 63 and (top >> key_bits) > 0:
        key_bits += 1
    # Keys too wide to carry their row index in the low bits carry it in a second array.
    packed = index_bits + key_bits <= 63
    passes = (key_bits + max_digit_bits - 1) // max_digit_bits
    digit = (key_bits + passes - 1) // passes  # equal digits: 27 bits in 3 passes of 9, not 12 + 12 + 3
    buckets = 1 << digit
    mask = buckets - 1
    count = np.zeros((passes, buckets), np.int64)
    for i in range(n):  # every pass's histogram in one read
        v = keys[i]
        for d in range(passes):
            count[d, (v >> (d * digit)) & mask] += 1
    first = index_bits if packed else 0
    cur = np.empty(n, np.int64)
    order = np.arange(n)
    for i in range(n):
        cur[i] = (keys[i] << index_bits) | i if packed else keys[i]
    nxt = np.empty_like(cur)
    nxt_order = np.empty(n if not packed else 0, np.int64)
    for d in range(passes):
        shift = first + d * digit
        c = count[d]
        if c[(cur[0] >> shift) & mask] == n:  # a digit all keys share moves nothing
            continue
        total = 0
        for b in range(buckets):
            t = c[b]
            c[b] = total
            total += t
        for i in range(n):  # stable: equal digits keep their order
            v = cur[i]
            b = (v >> shift) & mask
            j = c[b]
            c[b] = j + 1
            nxt[j] = v
            if not packed:
                nxt_order[j] = order[i]
        cur, nxt = nxt, cur
        if not packed:
            order, nxt_order = nxt_order, order
    if packed:
        low = (1 << index_bits) - 1
        for i in range(n):
            order[i] = cur[i] & low
            cur[i] >>= index_bits
    return order, cur


def radix_sorted_order(keys: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(N,) non-negative int64 keys -> (order, keys[order]) with ``order`` the stable argsort: a least
    significant digit radix sort, linear in N (``lidar_denoise.sorted_order`` is the numpy twin)."""
    keys = np.ascontiguousarray(keys, dtype=np.int64)
    if len(keys) and keys.min() < 0:
        raise ValueError("radix_sorted_order: keys must be non-negative")
    order, cur = _radix_order(keys, _MAX_DIGIT_BITS)
    return order.astype(np.intp, copy=False), cur


@_jit
def _lower_bound(keys: np.ndarray, value: int, lo: int, hi: int) -> int:
    """The first position in keys[lo:hi] (sorted) whose key is >= value, or hi."""
    while lo < hi:
        mid = (lo + hi) >> 1
        if keys[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@_jit
def _within(xs, ys, zs, s, qx, qy, qz, r2q) -> bool:
    """Whether point s lies within r2q (squared) of the query: the float64 squared distance summed x, y,
    z in that order, as the numpy search sums it."""
    dx = xs[s] - qx
    d2 = dx * dx
    dy = ys[s] - qy
    d2 += dy * dy
    dz = zs[s] - qz
    d2 += dz * dz
    return d2 <= r2q


@_jit
def _count_segment(keys, start, end, xs, ys, zs, qx, qy, qz, r2q, p, lo_key, hi_key, found, k):
    """Adds to ``found`` the points with keys in [lo_key, hi_key], looked for in positions [start, end),
    within r2q of the query (sort position p, itself not counted); stops at k. ``xs, ys, zs``: float64
    coordinates in sort order."""
    s = _lower_bound(keys, lo_key, start, end)
    while s < end and keys[s] <= hi_key and found < k:
        if s != p and _within(xs, ys, zs, s, qx, qy, qz, r2q):
            found += 1
        s += 1
    return found


@_jit
def _isolated_sorted(
    x,
    y,
    z,
    r,
    r2,
    dist,
    elevation,
    azimuth,
    decide,
    order,
    keys,
    k,
    window,
    row_step,
    ln_near,
    near,
    num_elev,
    az_bits,
    pad,
):
    m = order.shape[0]
    num_azim = 1 << az_bits
    scale = num_azim / (2 * math.pi)
    out = np.zeros(m, np.bool_)
    # the coordinates in sort order: every scan below then reads memory in sequence
    xs, ys, zs, r2s = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    open_ = np.empty(m, np.bool_)
    for p in range(m):
        o = order[p]
        xs[p], ys[p], zs[p], r2s[p], open_[p] = np.float64(x[o]), np.float64(y[o]), np.float64(z[o]), r2[o], decide[o]
    # where each (range row, elevation row) starts in sort order: most rows are empty, and a lookup
    # finds that without a binary search
    num_rows = (keys[m - 1] >> az_bits) + 1 if m else 0
    row_start = np.zeros(num_rows + 1, np.int64)
    for p in range(m):
        row_start[(keys[p] >> az_bits) + 1] += 1
    for t in range(num_rows):
        row_start[t + 1] += row_start[t]
    for p in range(m):
        if not open_[p]:
            continue
        qx, qy, qz = xs[p], ys[p], zs[p]
        r2q = r2s[p]
        found = 0
        # the sort-order neighbours first: on a surface they settle most points at once
        for s in range(max(0, p - window), min(m - 1, p + window) + 1):
            if s != p and _within(xs, ys, zs, s, qx, qy, qz, r2q):
                found += 1
                if found >= k:
                    break
        if found >= k:
            continue
        # the full search, with the bounds of lidar_denoise.isolated_spherical (b); counted afresh
        found = 0
        q = order[p]
        dq, rq = dist[q], r[q]
        row_lo = int((math.log(max((dq - rq) * (1 - pad) - pad, near)) - ln_near) / row_step)
        row_hi = int((math.log(max((dq + rq) * (1 + pad) + pad, near)) - ln_near) / row_step)
        sep = math.pi
        if rq * (1 + pad) < dq:
            sep = math.asin(rq * (1 + pad) / dq) + pad
        el = elevation[q]
        el_lo = int(max((el - sep + math.pi / 2) / row_step, 0.0))
        el_hi = int(min((el + sep + math.pi / 2) / row_step, num_elev - 1.0))
        span = math.pi
        worst = abs(el) + pad
        if worst + sep < math.pi / 2:
            span = math.asin(min(math.sin(sep) / math.cos(worst), 1.0)) + pad
        az = azimuth[q]
        a = int(math.floor((az - span + math.pi) * scale))
        b = int(math.floor((az + span + math.pi) * scale))
        if b - a >= num_azim - 1 or span >= math.pi:
            a, b = 0, num_azim - 1
        for row in range(row_lo, row_hi + 1):
            for e in range(el_lo, el_hi + 1):
                cell_row = row * num_elev + e
                if cell_row >= num_rows:
                    break
                start, end = row_start[cell_row], row_start[cell_row + 1]
                if start == end:
                    continue
                base = cell_row << az_bits
                found = _count_segment(
                    keys,
                    start,
                    end,
                    xs,
                    ys,
                    zs,
                    qx,
                    qy,
                    qz,
                    r2q,
                    p,
                    base + max(a, 0),
                    base + min(b, num_azim - 1),
                    found,
                    k,
                )
                if a < 0:
                    found = _count_segment(
                        keys,
                        start,
                        end,
                        xs,
                        ys,
                        zs,
                        qx,
                        qy,
                        qz,
                        r2q,
                        p,
                        base + a + num_azim,
                        base + num_azim - 1,
                        found,
                        k,
                    )
                if b >= num_azim:
                    found = _count_segment(
                        keys, start, end, xs, ys, zs, qx, qy, qz, r2q, p, base, base + b - num_azim, found, k
                    )
                if found >= k:
                    break
            if found >= k:
                break
        out[q] = found < k
    return out


def isolated_sorted(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    r: np.ndarray,
    dist: np.ndarray,
    elevation: np.ndarray,
    azimuth: np.ndarray,
    decide: np.ndarray,
    order: np.ndarray,
    keys: np.ndarray,
    k: int,
    window: int,
    row_step: float,
    near: float,
    num_elev: int,
    az_bits: int,
    pad: float,
) -> np.ndarray:
    """The outlier decision of ``lidar_denoise.isolated_spherical`` once its points are sorted: (M,) bool,
    True where a point to ``decide`` has fewer than ``k`` others within its ``r`` (float64 distances).

    ``x, y, z`` (M,) float32 or float64; ``r, dist, elevation, azimuth`` (M,) float64 as that function
    computes them; ``order, keys`` its sort of the (row, azimuth cell) keys. Each point stops at its
    ``k``-th neighbour: first among its ``window`` sort-order neighbours, then in the full search.
    """
    r = np.ascontiguousarray(r, dtype=np.float64)
    return _isolated_sorted(
        x,
        y,
        z,
        r,
        r * r,
        np.ascontiguousarray(dist, dtype=np.float64),
        np.ascontiguousarray(elevation, dtype=np.float64),
        np.ascontiguousarray(azimuth, dtype=np.float64),
        np.ascontiguousarray(decide, dtype=np.bool_),
        np.ascontiguousarray(order, dtype=np.int64),
        np.ascontiguousarray(keys, dtype=np.int64),
        int(k),
        int(window),
        float(row_step),
        math.log(near),
        float(near),
        int(num_elev),
        int(az_bits),
        float(pad),
    )


@_jit
def _voxel_means(keys, rows, points, max_points):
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
    """The grouping step of ``lidar.voxelize`` from sorted keys: ``keys`` (N,) int64 sorted, ``rows`` (N,)
    the row of each in ``points`` (N_in, C) -> (unique keys (V,), counts (V,), num_points
    (V,), features (V, C) float32): each voxel's mean of its first ``max_points`` rows, summed in float64
    in input order as the numpy path's ``bincount`` sums them."""
    return _voxel_means(
        np.ascontiguousarray(keys, dtype=np.int64),
        np.ascontiguousarray(rows, dtype=np.int64),
        np.ascontiguousarray(points),
        int(max_points),
    )


# --- aggregation -------------------------------------------------------------------------------------
@_jit
def _sweep_into(T, raw, out, scale, scaled, lag, check, intensity_max, beams):
    bad = -1
    ring_col = raw.shape[1] > 4
    for i in range(raw.shape[0]):
        x, y, z = np.float64(raw[i, 0]), np.float64(raw[i, 1]), np.float64(raw[i, 2])
        for r in range(3):
            out[i, r] = T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3]
        out[i, 3] = raw[i, 3] * scale if scaled else raw[i, 3]
        out[i, 4] = lag
        if check and bad < 0:
            v = raw[i, 3]
            if not (v >= 0 and v <= intensity_max):
                bad = i
            elif ring_col:
                g = raw[i, 4]
                if not (g >= 0 and g < beams and g == math.floor(g)):
                    bad = i
    return bad


def sweep_into(T: np.ndarray, raw: np.ndarray, out: np.ndarray, intensity_scale: float, lag: float, sensor=None) -> int:
    """One sweep's rows of ``lidar.aggregate_refs``: ``out`` (N, 5) float32 gets x, y, z moved by the
    (4, 4) ``T`` (float64 arithmetic, as ``lidar._transform_into``), the intensity ``raw[:, 3]`` (times
    ``intensity_scale`` in float32 unless it is 1) and the time lag. With a ``sensor``
    (``tacocc_prep.lidar_sensor.LidarSensor``), the same pass looks for the first row whose columns are not
    that sensor's (``lidar_sensor.check_columns``' test) and returns it, -1 when there is none."""
    check = sensor is not None
    return int(
        _sweep_into(
            np.ascontiguousarray(T, dtype=np.float64),
            raw,
            out,
            np.float32(intensity_scale),
            intensity_scale != 1.0,
            float(lag),
            check,
            np.float32(sensor.intensity_max if check else 0.0),
            np.float32(sensor.beams if check and sensor.ring_column else 0),
        )
    )


# --- denoise: the cheap tests (steps 1-4 of lidar_denoise) in one pass ---------------------------------
@_jit
def _screen(
    points,
    files,
    origin,
    reach2,
    to_ego,
    box_lo,
    box_hi,
    min_range2,
    lower,
    upper,
    grown_lower,
    grown_upper,
    codes,
    ground_z,
    ghost_margin,
    ghost_slope,
):
    n = points.shape[0]
    reason = np.zeros(n, np.uint8)
    candidate = np.zeros(n, np.bool_)
    non_finite, too_close, ego, below_ground, out_of_range = codes[0], codes[1], codes[2], codes[3], codes[4]
    for i in range(n):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            reason[i] = non_finite
            continue
        f = files[i]
        d = x - origin[f, 0]
        own2 = d * d
        t = y - origin[f, 1]
        own2 += t * t
        t = z - origin[f, 2]
        own2 += t * t
        if own2 < min_range2:
            reason[i] = too_close
            continue
        if own2 <= reach2[f]:
            inside = True
            for r in range(3):
                T = to_ego[f, r]
                e = T[0] * x + T[1] * y + T[2] * z + T[3]
                if not (e >= box_lo[r] and e <= box_hi[r]):
                    inside = False
                    break
            if inside:
                reason[i] = ego
                continue
        T = to_ego[f]
        e0 = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
        e1 = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
        e2 = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
        if e2 < ground_z - (ghost_margin + ghost_slope * math.sqrt(e0 * e0 + e1 * e1)):
            reason[i] = below_ground
            continue
        if x >= lower[0] and x < upper[0] and y >= lower[1] and y < upper[1] and z >= lower[2] and z < upper[2]:
            candidate[i] = True
            continue
        reason[i] = out_of_range
        candidate[i] = (
            x >= grown_lower[0]
            and x < grown_upper[0]
            and y >= grown_lower[1]
            and y < grown_upper[1]
            and z >= grown_lower[2]
            and z < grown_upper[2]
        )
    return reason, candidate


def screen_points(
    points: np.ndarray,
    files: np.ndarray,
    origin: np.ndarray,
    reach2: np.ndarray,
    to_ego: np.ndarray,
    box_lo: np.ndarray,
    box_hi: np.ndarray,
    min_range: float,
    lower: np.ndarray,
    upper: np.ndarray,
    grown_lower: np.ndarray,
    grown_upper: np.ndarray,
    codes: Tuple[int, int, int, int, int],
    ghost: Tuple[float, float, float],
) -> Tuple[np.ndarray, np.ndarray]:
    """Steps 1-5 of ``lidar_denoise.denoise_points`` in one pass over (N, >=3) ``points``: (N,) uint8
    reasons (``codes``: non_finite, too_close, ego, below_ground, out_of_range; 0 kept) and (N,) bool
    outlier-search candidates (kept, or out of range but inside the grown box ``[grown_lower, grown_upper)``).

    Per sweep f = ``files[i]``: ``origin[f]`` (3,) its sensor in the keyframe frame, ``reach2[f]`` the
    squared reach of the ego box from it, ``to_ego[f]`` (3, 4) keyframe frame -> its ego frame;
    ``ghost`` = (ground_z, ghost_margin, ghost_slope). The same float64 arithmetic as the numpy steps,
    in the same order.
    """
    return _screen(
        points,
        np.ascontiguousarray(files, dtype=np.int64),
        np.ascontiguousarray(origin, dtype=np.float64),
        np.ascontiguousarray(reach2, dtype=np.float64),
        np.ascontiguousarray(to_ego, dtype=np.float64),
        *(np.ascontiguousarray(v, dtype=np.float64) for v in (box_lo, box_hi)),
        float(min_range) ** 2,
        *(np.ascontiguousarray(v, dtype=np.float64) for v in (lower, upper, grown_lower, grown_upper)),
        np.asarray(codes, dtype=np.uint8),
        *(float(v) for v in ghost),
    )


@_jit
def _gather_candidates(points, rows):
    m = rows.shape[0]
    x = np.empty(m, points.dtype)
    y = np.empty(m, points.dtype)
    z = np.empty(m, points.dtype)
    dist = np.empty(m, np.float64)
    for j in range(m):
        i = rows[j]
        x[j], y[j], z[j] = points[i, 0], points[i, 1], points[i, 2]
        a, b, c = np.float64(x[j]), np.float64(y[j]), np.float64(z[j])
        dist[j] = math.sqrt(a * a + b * b + c * c)
    return x, y, z, dist


def gather_candidates(points: np.ndarray, rows: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The x, y, z columns (M,) of ``points[rows]`` in the points' dtype, and their float64 range from the
    origin (M,), computed as ``sqrt(x * x + y * y + z * z)``."""
    return _gather_candidates(points, np.ascontiguousarray(rows, dtype=np.int64))


# --- denoise: spherical keys --------------------------------------------------------------------------
_TAN_PI_8 = 0.41421356237309503


@_jit
def _atan_01(t):
    """atan(t) for 0 <= t <= 1: reduced to |u| <= tan(pi / 8) and Cephes' atanf polynomial (absolute error
    below 2e-7 rad, tested against numpy's arctan2)."""
    base = 0.0
    if t > _TAN_PI_8:
        t = (t - 1.0) / (t + 1.0)
        base = math.pi / 4
    z = t * t
    poly = ((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1
    return base + (poly * z * t + t)


@_jit
def fast_atan2(y: float, x: float) -> float:
    """atan2(y, x) in [-pi, pi] to within 2e-7 rad, several times faster than libm's."""
    ax, ay = abs(x), abs(y)
    if ax == 0.0 and ay == 0.0:
        return 0.0
    if ay <= ax:
        a = _atan_01(ay / ax)
    else:
        a = math.pi / 2 - _atan_01(ax / ay)
    if x < 0.0:
        a = math.pi - a
    return -a if y < 0.0 else a


@_jit
def _spherical_keys(x, y, z, dist, row_step, ln_near, near, num_elev, az_bits):
    m = x.shape[0]
    keys = np.empty(m, np.int64)
    elevation = np.empty(m, np.float64)
    azimuth = np.empty(m, np.float64)
    num_azim = 1 << az_bits
    scale = num_azim / (2 * math.pi)
    for i in range(m):
        xi, yi, zi = np.float64(x[i]), np.float64(y[i]), np.float64(z[i])
        el = fast_atan2(zi, math.sqrt(xi * xi + yi * yi))
        az = fast_atan2(yi, xi)
        elevation[i] = el
        azimuth[i] = az
        row = int((math.log(max(dist[i], near)) - ln_near) / row_step) * num_elev + int((el + math.pi / 2) / row_step)
        keys[i] = (row << az_bits) | min(max(int((az + math.pi) * scale), 0), num_azim - 1)
    return keys, elevation, azimuth


def spherical_keys(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    dist: np.ndarray,
    row_step: float,
    near: float,
    num_elev: int,
    az_bits: int,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sort keys of ``lidar_denoise.isolated_spherical`` ((ln d row, elevation row) << az_bits | azimuth
    cell), with ``fast_atan2`` angles: (M,) int64 keys, (M,) float64 elevation and azimuth. The search
    bounds carry 1e-5 rad of slack, so angles within 2e-7 of the true ones keep them sound."""
    return _spherical_keys(
        x,
        y,
        z,
        np.ascontiguousarray(dist, dtype=np.float64),
        float(row_step),
        math.log(near),
        float(near),
        int(num_elev),
        int(az_bits),
    )


# --- voxelize: the linear voxel key -------------------------------------------------------------------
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
    """``lidar.voxelize``'s keys: for the (N, >=3) points inside ``[lower, upper)``, (M,) int64 linear voxel
    indices (x major) and (M,) their rows, by the same float64 arithmetic."""
    f64 = lambda v: np.ascontiguousarray(v, dtype=np.float64)  # noqa: E731
    return _voxel_keys(points, f64(lower), f64(upper), f64(size), np.asarray(shape, dtype=np.int64))


# --- the sky mask's evidence: the returns a camera sees above its horizon, in pixels ------------------
@_jit
def _sky_usable(
    points,
    surfaces,
    from_keyframe,
    to_ego,
    ground,
    clear,
    slope,
    el_bounds,
    az_cos,
    az_sin,
    margin_frac,
    margin_m,
    check,
):
    n = points.shape[0]
    n_el = el_bounds.shape[0] - 1
    n_az = az_cos.shape[0]
    use = np.zeros(n, np.bool_)
    nearest = np.full((n_el, n_az), np.inf)
    cell = np.full(n, -1, np.int64)  # an earlier return's direction bin, -1 where none is looked up
    dist = np.empty(n, np.float64)
    # the elevation of the first bin's centre and the bins' spacing: fast_atan2 guesses each bin to within
    # one, and the bounds' own sides (elementary arithmetic, as the twin's) decide
    el_lo = 0.5 * (math.asin(el_bounds[0]) + math.asin(el_bounds[1]))
    el_step = (math.asin(el_bounds[n_el]) - math.asin(el_bounds[0])) / n_el
    for i in range(n):
        if not surfaces[i]:
            continue
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        e0 = to_ego[0, 0] * x + to_ego[0, 1] * y + to_ego[0, 2] * z + to_ego[0, 3]
        e1 = to_ego[1, 0] * x + to_ego[1, 1] * y + to_ego[1, 2] * z + to_ego[1, 3]
        e2 = to_ego[2, 0] * x + to_ego[2, 1] * y + to_ego[2, 2] * z + to_ego[2, 3]
        use[i] = e2 - ground >= clear - slope * math.sqrt(e0 * e0 + e1 * e1)
        if not check or not (from_keyframe[i] or use[i]):
            continue
        r = math.sqrt(x * x + y * y + z * z)
        s = z / r if r > 0 else 0.0
        if not (s >= el_bounds[0] and s < el_bounds[n_el]):
            continue
        e = min(max(int(math.floor((fast_atan2(z, math.sqrt(x * x + y * y)) - el_lo) / el_step + 0.5)), 0), n_el - 1)
        if s < el_bounds[e]:
            e -= 1
        elif s >= el_bounds[e + 1]:
            e += 1
        k = int(math.floor((fast_atan2(y, x) + math.pi) * (n_az / (2 * math.pi))))
        k = k - n_az if k >= n_az else (k + n_az if k < 0 else k)
        k1 = k + 1 if k + 1 < n_az else 0
        if az_cos[k] * y - az_sin[k] * x < 0:
            k = k - 1 if k > 0 else n_az - 1
        elif az_cos[k1] * y - az_sin[k1] * x >= 0:
            k = k1
        if from_keyframe[i]:
            if r < nearest[e, k]:
                nearest[e, k] = r
        else:
            cell[i] = e * n_az + k
            dist[i] = r
    if not check:
        return use
    for i in range(n):
        c = cell[i]
        if c < 0:
            continue
        e, k = c // n_az, c % n_az
        near = min(nearest[e, k], nearest[e, k - 1 if k > 0 else n_az - 1], nearest[e, k + 1 if k + 1 < n_az else 0])
        if near > dist[i] * (1.0 + margin_frac) + margin_m:
            use[i] = False
    return use


def sky_usable(
    points: np.ndarray,
    surfaces: np.ndarray,
    from_keyframe: np.ndarray,
    to_ego: np.ndarray,
    ground: float,
    clear: float,
    slope: float,
    el_bounds: np.ndarray,
    az_cos: np.ndarray,
    az_sin: np.ndarray,
    margin_frac: float,
    margin_m: float,
    check: bool,
) -> np.ndarray:
    """``sky_evidence.sky_usable_numpy`` as two loops: (N,) bool, the ``surfaces`` among the (N, >=3)
    points above the horizon line (``sky_pixels``' test) less, where ``check``, the earlier sweeps'
    returns the keyframe's (``from_keyframe``) see through (``sky_evidence.seen_through``'s rule on the
    direction bins ``el_bounds`` (n_el + 1) sines, ``az_cos``/``az_sin`` (n_az) the azimuth boundaries);
    float64 arithmetic in the twin's order, so the same decisions."""
    f64 = lambda v: np.ascontiguousarray(v, dtype=np.float64)  # noqa: E731
    return _sky_usable(
        points,
        np.ascontiguousarray(surfaces, dtype=np.bool_),
        np.ascontiguousarray(from_keyframe, dtype=np.bool_),
        f64(to_ego),
        float(ground),
        float(clear),
        float(slope),
        f64(el_bounds),
        f64(az_cos),
        f64(az_sin),
        float(margin_frac),
        float(margin_m),
        bool(check),
    )


@_jit
def _sky_pixels(points, to_ego, ground, clear, slope, mats, min_depth, width, height):
    n = points.shape[0]
    C = mats.shape[0]
    us = np.empty((C, n), np.float32)
    vs = np.empty((C, n), np.float32)
    counts = np.zeros(C, np.int64)
    for i in range(n):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        e0 = to_ego[0, 0] * x + to_ego[0, 1] * y + to_ego[0, 2] * z + to_ego[0, 3]
        e1 = to_ego[1, 0] * x + to_ego[1, 1] * y + to_ego[1, 2] * z + to_ego[1, 3]
        e2 = to_ego[2, 0] * x + to_ego[2, 1] * y + to_ego[2, 2] * z + to_ego[2, 3]
        if not (e2 - ground >= clear - slope * math.sqrt(e0 * e0 + e1 * e1)):
            continue
        for c in range(C):
            d = mats[c, 2, 0] * x + mats[c, 2, 1] * y + mats[c, 2, 2] * z + mats[c, 2, 3]
            if not (d >= min_depth):
                continue
            u = (mats[c, 0, 0] * x + mats[c, 0, 1] * y + mats[c, 0, 2] * z + mats[c, 0, 3]) / d
            v = (mats[c, 1, 0] * x + mats[c, 1, 1] * y + mats[c, 1, 2] * z + mats[c, 1, 3]) / d
            if u >= 0 and u < width and v >= 0 and v < height:
                k = counts[c]
                us[c, k] = u
                vs[c, k] = v
                counts[c] = k + 1
    return us, vs, counts


def sky_pixels(
    points: np.ndarray,
    to_ego: np.ndarray,
    ground: float,
    clear: float,
    slope: float,
    mats: np.ndarray,
    min_depth: float,
    width: int,
    height: int,
):
    """``sky_evidence.sky_pixels_numpy`` as one loop: [(M_c, 2) float32 pixel (u, v)] per camera of the
    (N, >=3) points above the horizon line (``ego z - ground >= clear - slope * rho``, ``to_ego`` (3, 4)),
    projected by ``mats`` (C, 3, 4) (pixel u, v times depth; depth) when at least ``min_depth`` in front
    and inside ``width`` x ``height``; float64 arithmetic in the twin's order, so the same values."""
    us, vs, counts = _sky_pixels(
        points,
        np.ascontiguousarray(to_ego, dtype=np.float64),
        float(ground),
        float(clear),
        float(slope),
        np.ascontiguousarray(mats, dtype=np.float64),
        float(min_depth),
        float(width),
        float(height),
    )
    return [np.stack([us[c, :k], vs[c, :k]], axis=1) for c, k in enumerate(counts)]
