"""Conditional filtering of aggregated lidar sweeps (the paper's "denoise raw lidar point clouds").

A point is dropped for the first of these reasons that holds (``REASONS``, in order):

1-5. ``non_finite``, ``too_close``, ``ego``, ``below_ground``, ``out_of_range``: the screen
   (``screen.py`` says what each means), one pass before the search.
6. ``outlier``: an isolated return (rain, dust, a multipath echo): fewer than
   ``cfg.outlier_neighbors`` other points within ``r(d) = max(outlier_radius, outlier_slope * d)``,
   ``d`` the distance from the keyframe sensor.

Why a radius that grows with range: the beams diverge, so real returns on a surface are spaced
proportionally to their range (one azimuth step, 0.0058 d on the HDL-32E, along a ring; one beam step,
0.023 d, across rings) and spread in range where a beam grazes rough ground or meets leaves, while
spurious returns are isolated at every range. ``LidarConfig.outlier_slope`` derives the slope from the
sensor. A fixed radius either keeps the near-range noise or drops the sparse far surfaces; open3d's
``remove_statistical_outlier`` compares each point's mean neighbour distance with the whole cloud's
mean and std, the same problem, and its ``remove_radius_outlier`` takes one radius and collects every
neighbour (dozens per point in the dense near field, where 10 sweeps overlap).

Step 6, here, judges only the survivors of the screen, and its neighbours are the survivors of steps 1-4
inside the range grown by the largest radius (so points at the grid's border keep their outside
neighbours).

How step 6 counts (``cfg.outlier_search``; the same criterion, found at different speeds):

- ``"spherical"`` (the default; single-threaded). The points are sorted by a spherical row
  (``ln d`` and the elevation, in steps of ``_ROW_STEP``: a row is a thin sector of a shell whose width
  grows with range as ``r(d)`` does) and within a row by azimuth. (a) Each point is compared with the
  ``_WINDOW`` points before and after it in that order by their distance (float32 with a margin that
  keeps it conservative, or float64), each point of a pair against its own radius; a point with ``k``
  others found so is certainly not isolated. On the synthetic world's clouds that settles ~97% of the
  points. Cell counts do worse, since a cell must fit inside the radius to prove anything: a point's own
  cell settles 60-70%, its cell and the 26 around it (smaller cells) ~90% for 27 lookups per point,
  measured on the same clouds. (b) Every other point gets the full search: from ``|d' - d| <= r``, an
  angular separation of at most ``asin(r / d)`` and the azimuth span ``asin(sin(sep) / cos(elevation))``
  (the whole circle when the neighbourhood holds a pole), the rows and azimuth intervals that can hold a
  point within ``r(d)`` are found by binary search in the sorted keys, and every point there is tested
  by its float64 distance. The decisions equal a brute-force count (tests check it, at the poles, around
  the sensor and across the azimuth seam). With numba (``compiled``, the default where it imports) the
  same search runs as the loops below (``isolated_sorted``, ``spherical_keys``), as do steps 1-5
  (``screen.screen_points``): the same decisions.
- ``"open3d"``: the previous implementation, kept as an independent reference and as the benchmarks'
  baseline: points that share a small cell (side ``r / sqrt(3)`` in range bands) with ``k`` others are
  kept, every other point asks open3d's exact kNN (``open3d.core.nns``, float32 distances) for its k-th
  nearest other point. It decides like the brute-force count but for float32 rounding at a tie.

Threads: the ``"spherical"`` search (numpy or numba), the transforms (see ``screen.apply_transform``) and the
range tests make no BLAS call and start no thread pool, so their results cannot depend on thread counts.
Only the ``"open3d"`` search runs in parallel (keep ``OPENBLAS_NUM_THREADS=1`` in workers: two BLAS threads fight open3d's pool on 2 cores).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np

from ..open3d_import import import_open3d
from . import compiled as numba_switch
from .aggregate import AggregatedSweeps
from .compiled import _jit, fast_atan2, sorted_order
from .config import LidarConfig
from .screen import KEPT, REASONS, screen

# Speed knobs of the "spherical" search; the decisions do not depend on them (tests vary them).
_ROW_STEP = 0.035  # rows: ln(d) and elevation steps (r(d) / d = 0.035 by default: a row is about r wide)
_WINDOW = 6  # sort-order neighbours each point is compared with before the full search (k is up to 4)
_NEAR = 0.5  # metres: points nearer the keyframe sensor share the first range row
_AZIMUTH_BITS = 20  # azimuth quantisation inside a row (2 pi / 2^20 rad: 0.4 mm at 70 m)
_PAD = 1e-5  # slack (relative, and radians) on the search bounds: float32 angles err by ~1e-7
_PAIR_CHUNK = 1 << 21  # candidate pairs held at once in the full search
_BAND_RATIO = 1.25  # range bands of the "open3d" search's crowded-cell shortcut


@dataclass(frozen=True)
class DenoiseResult:
    """``keep`` (N,) bool; ``reason`` (N,) uint8: 0 kept, else ``1 + REASONS.index(why)``."""

    keep: np.ndarray
    reason: np.ndarray

    @property
    def surface_returns(self) -> np.ndarray:
        """(N,) bool: the points kept and those dropped only for lying outside the grid, which are real
        returns all the same (what the sky masks take as evidence of a surface)."""
        return (self.reason == KEPT) | (self.reason == 1 + REASONS.index("out_of_range"))

    @property
    def counts(self) -> Dict[str, int]:
        """Points dropped per reason, and ``kept``."""
        hist = np.bincount(self.reason, minlength=len(REASONS) + 1)
        out = {name: int(hist[i + 1]) for i, name in enumerate(REASONS)}
        out["kept"] = int(hist[KEPT])
        return out


def _per_file(transforms: np.ndarray, num_files: int, name: str) -> np.ndarray:
    T = np.asarray(transforms, dtype=np.float64)
    if T.shape == (4, 4):
        T = np.broadcast_to(T, (num_files, 4, 4))
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) < num_files:
        raise ValueError(f"denoise_points: {name} must be (4, 4) or ({num_files}, 4, 4), got {np.shape(transforms)}")
    return T[:num_files]


def denoise_points(
    points: np.ndarray,
    cfg: LidarConfig,
    *,
    lidar_to_ego: np.ndarray,
    sweep_to_keyframe: Optional[np.ndarray] = None,
    source_file: Optional[np.ndarray] = None,
    compiled: Optional[bool] = None,
) -> DenoiseResult:
    """Which of (N, >=3) points in the keyframe lidar frame to keep, and why the others go.

    ``lidar_to_ego`` (4, 4) or (F, 4, 4): each sweep's calibration (sensor -> ego). ``sweep_to_keyframe``
    (F, 4, 4): each sweep's sensor frame -> the keyframe's (None: the points are one sweep in its own
    frame). ``source_file`` (N,): the sweep of each point (None: all sweep 0). ``denoise`` passes all
    three from an ``AggregatedSweeps``. Both transforms must be rigid. ``compiled``: the screen's and
    the "spherical" search's loops in numba (default: when it imports) or in numpy; the same decisions.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"denoise_points: points must have shape (N, >=3), got {pts.shape}")
    n = len(pts)
    files = np.zeros(n, np.intp) if source_file is None else np.asarray(source_file).astype(np.intp, copy=False)
    if files.shape != (n,) or (n and files.min() < 0):
        raise ValueError(f"denoise_points: source_file must be ({n},) non-negative ints, got shape {files.shape}")
    num_files = int(files.max()) + 1 if n else 1
    to_key = _per_file(np.eye(4) if sweep_to_keyframe is None else sweep_to_keyframe, num_files, "sweep_to_keyframe")
    calib = _per_file(lidar_to_ego, num_files, "lidar_to_ego")

    lower, upper = np.asarray(cfg.pc_range[:3], dtype=np.float64), np.asarray(cfg.pc_range[3:], dtype=np.float64)
    far_corners = np.stack(np.meshgrid(*zip(lower, upper), indexing="ij"), axis=-1).reshape(-1, 3)
    r_max = float(_radius(cfg, np.linalg.norm(far_corners, axis=1).max()))
    compiled = numba_switch.AVAILABLE if compiled is None else compiled
    fast = bool(compiled and cfg.outlier_search == "spherical")
    reason, is_candidate = screen(pts, cfg, files, to_key, calib, r_max, compiled=fast)
    if cfg.outlier_neighbors > 0:
        candidates = np.flatnonzero(is_candidate)
        decide = reason[candidates] == KEPT
        if fast:
            cx, cy, cz, dist = gather_candidates(pts, candidates)
            iso = isolated_spherical(cx, cy, cz, dist, decide, cfg, compiled=True)
        else:
            cx, cy, cz = (pts[candidates, a].astype(np.float64) for a in range(3))
            dist = np.sqrt(cx * cx + cy * cy + cz * cz)
            if cfg.outlier_search == "open3d":
                iso = _isolated_open3d(np.stack([cx, cy, cz], axis=1), dist, decide, cfg)
            else:
                if pts.dtype == np.float32:  # exact in float32, so the window pass may run in float32
                    cx, cy, cz = (c.astype(np.float32) for c in (cx, cy, cz))
                iso = isolated_spherical(cx, cy, cz, dist, decide, cfg, compiled=False)
        reason[candidates[iso]] = 1 + REASONS.index("outlier")  # only points to decide can be isolated
    return DenoiseResult(reason == KEPT, reason)


def denoise(
    sweeps: AggregatedSweeps, cfg: LidarConfig = LidarConfig(), compiled: Optional[bool] = None
) -> DenoiseResult:
    """Which aggregated points to keep, and why the others go (``denoise_points``): not finite,
    too close to their sweep's sensor, on the vehicle (in their own sweep's ego frame), outside the grid's
    range, or isolated. ``compiled``: numba loops or numpy (default: numba when it imports); the same result."""
    return denoise_points(
        sweeps.points,
        cfg,
        lidar_to_ego=sweeps.lidar_to_ego,
        sweep_to_keyframe=sweeps.sweep_to_keyframe,
        source_file=sweeps.source_file,
        compiled=compiled,
    )


def _radius(cfg: LidarConfig, d: np.ndarray) -> np.ndarray:
    """The neighbour radius at range ``d``: ``max(outlier_radius, outlier_slope * d)``."""
    return np.maximum(cfg.outlier_radius, cfg.outlier_slope * np.asarray(d, dtype=np.float64))


# --- the "spherical" search -------------------------------------------------------------------------
def isolated_spherical(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    dist: np.ndarray,
    decide: np.ndarray,
    cfg: LidarConfig,
    *,
    row_step: float = _ROW_STEP,
    window: int = _WINDOW,
    compiled: Optional[bool] = None,
) -> np.ndarray:
    """(M,) coordinates of the candidates (float32 or float64 arrays), their ranges ``dist`` (M,) and which
    of them to decide for (M,) bool -> (M,) bool: isolated, i.e. fewer than ``cfg.outlier_neighbors``
    other candidates within ``r(d)``, distances taken in float64.

    Exact for any ``row_step`` > 0 and ``window`` >= 0 (speed knobs). Float32 coordinates are exact
    float32 values, so the window pass runs in float32 (with a margin that keeps it conservative).
    """
    k = cfg.outlier_neighbors
    m = len(x)
    out = np.zeros(m, bool)
    if not decide.any():
        return out
    if m <= k:  # too few candidates for anyone to have k others
        out[decide] = True
        return out
    r = _radius(cfg, dist)
    compiled = numba_switch.AVAILABLE if compiled is None else compiled
    num_elev = int(np.pi / row_step) + 2
    if compiled:
        keys, elevation, azimuth = spherical_keys(x, y, z, dist, row_step, _NEAR, num_elev, _AZIMUTH_BITS)
        order, keys = sorted_order(keys, True)
        return isolated_sorted(
            x,
            y,
            z,
            r,
            dist,
            elevation,
            azimuth,
            decide,
            order,
            keys,
            k,
            window,
            row_step,
            _NEAR,
            num_elev,
            _AZIMUTH_BITS,
            _PAD,
        )
    r2 = r * r
    # Spherical rows (float32 angles: the search bounds carry slack for their rounding).
    float32_exact = all(c.dtype == np.float32 for c in (x, y, z))
    x32, y32, z32 = (np.asarray(c, dtype=np.float32) for c in (x, y, z))
    ln_near = np.log(_NEAR)
    num_azim = 1 << _AZIMUTH_BITS
    scale = num_azim / (2 * np.pi)
    elevation = np.arctan2(z32, np.sqrt(x32 * x32 + y32 * y32)).astype(np.float64)
    azimuth = np.arctan2(y32, x32).astype(np.float64)
    row = _range_row(np.log(np.maximum(dist.astype(np.float32), np.float32(_NEAR))), ln_near, row_step)
    row *= num_elev
    row += ((elevation + np.pi / 2) / row_step).astype(np.int64)
    cell = np.minimum(((azimuth + np.pi) * scale).astype(np.int64), num_azim - 1)
    order, keys = sorted_order((row << _AZIMUTH_BITS) | cell, False)

    # (a) The window pass over the sort order.
    found = _window_counts(*((x32, y32, z32) if float32_exact else (x, y, z)), r2, order, window, float32_exact)
    open_pos = np.flatnonzero(decide[order] & (found < k))  # positions in the sort order, so in key order
    if len(open_pos) == 0:
        return out
    q = order[open_pos]

    # (b) The full search for the rest: bounds on range, elevation and azimuth of any point within r(d).
    dq, rq = dist[q], r[q]
    row_lo = _range_row(np.log(np.maximum((dq - rq) * (1 - _PAD) - _PAD, _NEAR)), ln_near, row_step)
    row_hi = _range_row(np.log(np.maximum((dq + rq) * (1 + _PAD) + _PAD, _NEAR)), ln_near, row_step)
    sep = np.full(len(q), np.pi)  # angular separation bound; the whole sphere when r(d) >= d
    apart = rq * (1 + _PAD) < dq
    sep[apart] = np.arcsin(rq[apart] * (1 + _PAD) / dq[apart]) + _PAD
    el = elevation[q]
    el_lo = np.maximum((el - sep + np.pi / 2) / row_step, 0).astype(np.int64)
    el_hi = np.minimum((el + sep + np.pi / 2) / row_step, num_elev - 1).astype(np.int64)
    span = np.full(len(q), np.pi)  # azimuth half-span; all of it when the neighbourhood holds a pole
    worst = np.abs(el) + _PAD
    capped = worst + sep < np.pi / 2
    span[capped] = np.arcsin(np.minimum(np.sin(sep[capped]) / np.cos(worst[capped]), 1.0)) + _PAD
    az = azimuth[q]
    az_lo = np.floor((az - span + np.pi) * scale).astype(np.int64)
    az_hi = np.floor((az + span + np.pi) * scale).astype(np.int64)
    whole = (az_hi - az_lo >= num_azim - 1) | (span >= np.pi)
    az_lo[whole], az_hi[whole] = 0, num_azim - 1

    # One segment per (query, range row, elevation row), split in two where the azimuth wraps.
    num_el = el_hi - el_lo + 1
    per_query = (row_hi - row_lo + 1) * num_el
    owner = np.repeat(np.arange(len(q)), per_query)
    local = np.arange(len(owner)) - np.repeat(np.cumsum(per_query) - per_query, per_query)
    base = ((row_lo[owner] + local // num_el[owner]) * num_elev + el_lo[owner] + local % num_el[owner]) << _AZIMUTH_BITS
    a, b = az_lo[owner], az_hi[owner]
    wrap_lo, wrap_hi = a < 0, b >= num_azim
    seg_owner = np.concatenate([owner, owner[wrap_lo], owner[wrap_hi]])
    seg_lo = np.concatenate([base + np.maximum(a, 0), base[wrap_lo] + a[wrap_lo] + num_azim, base[wrap_hi]])
    seg_hi = np.concatenate(
        [base + np.minimum(b, num_azim - 1), base[wrap_lo] + num_azim - 1, base[wrap_hi] + b[wrap_hi] - num_azim]
    )
    start = np.searchsorted(keys, seg_lo, "left")
    size = np.searchsorted(keys, seg_hi, "right") - start

    # Every point in the segments, by its float64 distance.
    neighbours = np.zeros(len(q), np.int64)
    ends = np.cumsum(size)
    bounds = np.searchsorted(ends, np.arange(0, int(ends[-1]) + _PAIR_CHUNK, _PAIR_CHUNK), "right")
    mine, mine_r2 = [c[q].astype(np.float64) for c in (x, y, z)], r2[q]
    for s0, s1 in zip(bounds[:-1], bounds[1:]):
        if s1 <= s0:
            continue
        sz = size[s0:s1]
        who = np.repeat(seg_owner[s0:s1], sz)
        pos = np.arange(len(who)) + np.repeat(start[s0:s1] - (np.cumsum(sz) - sz), sz)
        other = order[pos]
        d2 = np.zeros(len(pos))
        for c, cq in zip((x, y, z), mine):
            t = c[other].astype(np.float64)
            t -= cq[who]
            t *= t
            d2 += t
        hit = (d2 <= mine_r2[who]) & (pos != open_pos[who])
        neighbours += np.bincount(who[hit], minlength=len(q))
    out[q] = neighbours < k
    return out


def _range_row(log_d: np.ndarray, ln_near: float, row_step: float) -> np.ndarray:
    """The range row of ``ln(max(d, _NEAR))`` (float64 arithmetic, so data and bounds agree)."""
    return ((np.asarray(log_d, dtype=np.float64) - ln_near) / row_step).astype(np.int64)


def _window_counts(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, r2: np.ndarray, order: np.ndarray, window: int, float32: bool
) -> np.ndarray:
    """For each point (in sort order), how many of the ``window`` points before and after it in ``order``
    lie within its radius. In float32 the squared radius is shrunk by 1e-6: the float32 squared distance of
    exact float32 coordinates errs by less than 4e-7 relative, so every pair counted is truly within."""
    dtype = np.float32 if float32 else np.float64
    X, Y, Z = (c[order].astype(dtype, copy=False) for c in (x, y, z))
    R2 = (r2[order] * (1 - 1e-6)).astype(dtype) if float32 else r2[order]
    m = len(order)
    count = np.zeros(m, np.int32)
    diff, d2, hit = np.empty(m, dtype), np.empty(m, dtype), np.empty(m, bool)
    for j in range(1, min(window, m - 1) + 1):
        n = m - j
        t, e, h = diff[:n], d2[:n], hit[:n]
        np.subtract(X[j:], X[:n], out=t)
        np.multiply(t, t, out=e)
        for C in (Y, Z):
            np.subtract(C[j:], C[:n], out=t)
            t *= t
            e += t
        count[:n] += np.less_equal(e, R2[:n], out=h)
        count[j:] += np.less_equal(e, R2[j:], out=h)
    return count


# --- the "open3d" search (the previous implementation: a reference and the benchmarks' baseline) ----
def _crowded(xyz: np.ndarray, dist: np.ndarray, k: int, cfg: LidarConfig) -> np.ndarray:
    """(M,) bool: points that share a small cell with at least ``k`` others, so are surely not isolated.

    Cells are cubes of side r(e) / sqrt(3) (shrunk a hair against rounding), ``e`` the near edge of the
    point's range band (edges grow by ``_BAND_RATIO``): two points in one cell are then within
    r(e) <= r(d) of each other.
    """
    d0 = cfg.outlier_radius / cfg.outlier_slope if cfg.outlier_slope > 0 else np.inf
    band = np.floor(np.log(np.maximum(dist, d0) / d0) / np.log(_BAND_RATIO)) if np.isfinite(d0) else np.zeros(len(dist))
    side = 0.999 * _radius(cfg, d0 * _BAND_RATIO**band) / np.sqrt(3.0)
    cells = np.concatenate([band[:, None], np.floor(xyz / side[:, None])], axis=1).astype(np.int64)
    lo = cells.min(axis=0)
    span = cells.max(axis=0) - lo + 1
    c = cells - lo
    keys = ((c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2]) * span[3] + c[:, 3]
    _, cell_of, size = np.unique(keys, return_inverse=True, return_counts=True)
    return size[cell_of] > k


def _isolated_open3d(xyz: np.ndarray, dist: np.ndarray, decide: np.ndarray, cfg: LidarConfig) -> np.ndarray:
    """As ``isolated_spherical`` from (M, 3) candidates: the k-th nearest other candidate (open3d's exact
    kNN, float32, with the query itself among the k + 1 found) is farther than r(d) exactly when fewer
    than k others lie within r(d). Only points not already ``_crowded`` are queried."""
    k = cfg.outlier_neighbors
    out = np.zeros(len(xyz), bool)
    query = np.flatnonzero(decide)
    if len(query) == 0:
        return out
    if len(xyz) <= k:
        out[query] = True
        return out
    query = query[~_crowded(xyz, dist, k, cfg)[query]]
    if len(query) == 0:
        return out
    o3d = import_open3d()
    data = o3d.core.Tensor(np.ascontiguousarray(xyz, dtype=np.float32))
    search = o3d.core.nns.NearestNeighborSearch(data)
    search.knn_index()
    _, d2 = search.knn_search(o3d.core.Tensor(np.ascontiguousarray(xyz[query], dtype=np.float32)), k + 1)
    kth = d2.numpy()[:, k].astype(np.float64)
    out[query] = kth > _radius(cfg, dist[query]) ** 2
    return out


# --- the compiled loops of the "spherical" search -------------------------------------------------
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
        # the full search, with the bounds of isolated_spherical (b); counted afresh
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
    """The outlier decision of ``isolated_spherical`` once its points are sorted: (M,) bool,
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
    """The sort keys of ``isolated_spherical`` ((ln d row, elevation row) << az_bits | azimuth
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
