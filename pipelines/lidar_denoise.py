"""Conditional filtering of aggregated lidar sweeps (the paper's "denoise raw lidar point clouds").

A point is dropped for the first of these reasons that holds (``REASONS``, in order):

1. ``non_finite``: a NaN or inf coordinate.
2. ``too_close``: within ``cfg.min_range`` of the sensor of its own sweep.
3. ``ego``: inside the vehicle's body box (``ego_box``) in the ego frame *of its own sweep*. With
   ego-motion compensation a sweep's returns from the vehicle's roof are carried to where the vehicle
   was then, behind the keyframe's box, so testing the keyframe's box would miss them.
4. ``below_ground``: a mirror ghost, lower than the road (``cfg.ground_z``) in its own sweep's ego frame by
   more than ``ghost_margin + ghost_slope * rho`` (``rho`` its horizontal distance there). A beam that
   bounces off wet asphalt or a window returns from whatever the reflection meets, and the sensor puts
   that point along the original beam, beyond the reflector: below the road, in a coherent mirror
   image that no isolation test can see (what SemanticKITTI labels ``outlier``).
5. ``out_of_range``: outside the grid's half-open range ``[lower, upper)`` in the keyframe lidar frame
   (the same test as ``GridSpec.contains_points`` and ``voxelize``).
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

Steps 1-5 are cheap and come first; step 6 judges only their survivors, and its neighbours are the
survivors of steps 1-4 inside the range grown by the largest radius (so points at the grid's border keep
their outside neighbours). Steps 2-3 use that the transforms are rigid: the distance to a sweep's sensor
is the distance to its origin in the keyframe frame, and only points within reach of the ego box (the
farthest box corner from that sensor) are carried into the sweep's ego frame.

How step 5 counts (``cfg.outlier_search``; the same criterion, found at different speeds):

- ``"spherical"`` (the default; numpy only, single-threaded). The points are sorted by a spherical row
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
  same search runs as the loops of ``tacocc_prep.lidar_kernels``, as do steps 1-4: the same decisions.
- ``"open3d"``: the previous implementation, kept as an independent reference and as the benchmarks'
  baseline: points that share a small cell (side ``r / sqrt(3)`` in range bands) with ``k`` others are
  kept, every other point asks open3d's exact kNN (``open3d.core.nns``, float32 distances) for its k-th
  nearest other point. It decides like the brute-force count but for float32 rounding at a tie.

Threads: the ``"spherical"`` search (numpy or numba), the transforms (see ``apply_transform``) and the
range tests make no BLAS call and start no thread pool, so their results cannot depend on thread counts.
Only the ``"open3d"`` search runs in parallel (keep ``OPENBLAS_NUM_THREADS=1`` in workers: two BLAS threads fight open3d's pool on 2 cores).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Dict, Optional, Tuple

import numpy as np

from tacocc.geometry import invert_transform

from . import lidar_kernels
from .open3d_import import import_open3d

if TYPE_CHECKING:  # tacocc_prep.lidar imports this module (its denoise wraps denoise_points)
    from .lidar import LidarConfig

REASONS = ("non_finite", "too_close", "ego", "below_ground", "out_of_range", "outlier")
KEPT = 0  # reason code of a kept point; reason i + 1 is REASONS[i]
OUTLIER_SEARCHES = ("spherical", "open3d")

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


def apply_transform(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """(4, 4) transform on (N, >=3) points -> (N, 3) float64.

    Written as three scaled columns rather than ``xyz @ R.T``: the matrix product goes through BLAS,
    whose threads fight open3d's on 2 cores (measured), and for 3 columns it is about as fast (measured).
    """
    T = np.asarray(T, dtype=np.float64)
    x, y, z = (np.asarray(xyz[:, a], dtype=np.float64) for a in range(3))
    return np.stack([T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3] for r in range(3)], axis=1)


def ego_box(cfg: LidarConfig) -> Tuple[np.ndarray, np.ndarray]:
    """The box (lo, hi) in the ego frame whose points are the vehicle's own returns: the body box grown by
    ``ego_box_margin`` sideways, forwards, backwards and upwards, but with its bottom *raised* by it, so
    that returns from the ground beside the vehicle (z = 0 in the nuScenes ego frame) stay."""
    m = cfg.ego_box_margin
    lo = np.asarray(cfg.ego_box_min, dtype=np.float64) - np.array([m, m, -m])
    hi = np.asarray(cfg.ego_box_max, dtype=np.float64) + m
    return lo, hi


def sorted_order(keys: np.ndarray, compiled: Optional[bool] = None) -> Tuple[np.ndarray, np.ndarray]:
    """(N,) non-negative int64 keys -> (order, keys[order]): a stable argsort.

    ``compiled`` (default: when numba imports) runs ``lidar_kernels.radix_sorted_order``, a radix sort
    with the same answer, about 2x faster on 300,000 keys (5.5 against 12 ms). Otherwise the row index is
    packed into the low bits of each key so that one ``np.sort`` (several times faster than ``argsort``,
    and stable by construction since packed keys are distinct) does the work; keys too wide for that
    fall back to a stable ``argsort``.
    """
    keys = np.asarray(keys, dtype=np.int64)
    if lidar_kernels.AVAILABLE if compiled is None else compiled:
        return lidar_kernels.radix_sorted_order(keys)
    n = len(keys)
    bits = max(1, (n - 1).bit_length())
    top = int(keys.max()) if n else 0
    if top.bit_length() + bits > 63:
        order = np.argsort(keys, kind="stable")
        return order, keys[order]
    packed = keys << bits
    packed |= np.arange(n, dtype=np.int64)
    packed.sort()
    return packed & ((1 << bits) - 1), packed >> bits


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
    frame). ``source_file`` (N,): the sweep of each point (None: all sweep 0). ``tacocc_prep.lidar.denoise``
    passes all three from an ``AggregatedSweeps``. Both transforms must be rigid. ``compiled``: the
    "spherical" search's loops in numba (``tacocc_prep.lidar_kernels``; default: when it imports) or in
    numpy; the same decisions.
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

    lo, hi = ego_box(cfg)
    corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), axis=-1).reshape(-1, 3)
    reach2 = (((corners[None] - calib[:, None, :3, 3]) ** 2).sum(axis=-1).max(axis=1)) * (1 + 1e-9) + 1e-9
    lower, upper = np.asarray(cfg.pc_range[:3], dtype=np.float64), np.asarray(cfg.pc_range[3:], dtype=np.float64)
    far_corners = np.stack(np.meshgrid(*zip(lower, upper), indexing="ij"), axis=-1).reshape(-1, 3)
    r_max = float(_radius(cfg, np.linalg.norm(far_corners, axis=1).max()))
    compiled = lidar_kernels.AVAILABLE if compiled is None else compiled
    if compiled and cfg.outlier_search == "spherical":
        to_ego = np.stack([(calib[f] @ invert_transform(to_key[f]))[:3] for f in range(num_files)])
        codes = tuple(
            1 + REASONS.index(why) for why in ("non_finite", "too_close", "ego", "below_ground", "out_of_range")
        )
        reason, is_candidate = lidar_kernels.screen_points(
            pts,
            files,
            to_key[:, :3, 3],
            reach2,
            to_ego,
            lo,
            hi,
            cfg.min_range,
            lower,
            upper,
            lower - r_max,
            upper + r_max,
            codes,
            (cfg.ground_z, cfg.ghost_margin, cfg.ghost_slope),
        )
        if cfg.outlier_neighbors > 0:
            candidates = np.flatnonzero(is_candidate)
            decide = reason[candidates] == KEPT
            cx, cy, cz, dist = lidar_kernels.gather_candidates(pts, candidates)
            iso = isolated_spherical(cx, cy, cz, dist, decide, cfg, compiled=True)
            reason[candidates[iso]] = 1 + REASONS.index("outlier")
        return DenoiseResult(reason == KEPT, reason)

    reason = np.zeros(n, np.uint8)

    def drop(mask: np.ndarray, why: str) -> None:
        reason[(reason == KEPT) & mask] = 1 + REASONS.index(why)

    x, y, z = (np.array(pts[:, a], dtype=np.float64) for a in range(3))  # contiguous float64 columns
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    if not finite.all():
        drop(~finite, "non_finite")
        for c in (x, y, z):  # dropped already; keeps the arithmetic below quiet
            c[~np.isfinite(c)] = 0.0

    # Each sweep's returns are tested in that sweep's own sensor and ego frames. Rigid transforms: the
    # distance to the sweep's sensor is the distance to its origin in the keyframe frame, and a point in
    # the ego box is no farther from that sensor than the box's farthest corner.
    origin = to_key[:, :3, 3]
    own2, reach = _per_point_origin_tests(x, y, z, files, origin, reach2)
    drop(own2 < cfg.min_range**2, "too_close")
    near = np.flatnonzero(reach & (reason == KEPT))
    for f in np.unique(files[near]):
        rows = near[files[near] == f]
        ego = apply_transform(calib[f] @ invert_transform(to_key[f]), np.stack([x[rows], y[rows], z[rows]], axis=1))
        reason[rows[np.all((ego >= lo) & (ego <= hi), axis=1)]] = 1 + REASONS.index("ego")

    # Mirror ghosts: below the road in the point's own sweep's ego frame (the same float64 arithmetic as
    # the numba kernel, row by row of that frame)
    left = np.flatnonzero(reason == KEPT)
    for f in np.unique(files[left]):
        rows = left[files[left] == f]
        T = (calib[f] @ invert_transform(to_key[f]))[:3]
        e = [T[r, 0] * x[rows] + T[r, 1] * y[rows] + T[r, 2] * z[rows] + T[r, 3] for r in range(3)]
        rho = np.sqrt(e[0] * e[0] + e[1] * e[1])
        low = e[2] < cfg.ground_z - (cfg.ghost_margin + cfg.ghost_slope * rho)
        reason[rows[low]] = 1 + REASONS.index("below_ground")

    drop(~_in_box(x, y, z, lower, upper), "out_of_range")

    if cfg.outlier_neighbors > 0:
        # Neighbour candidates: survivors of steps 1-3 inside the range grown by the largest radius.
        decide_all = reason == KEPT
        beyond = np.flatnonzero(reason == 1 + REASONS.index("out_of_range"))
        beyond = beyond[_in_box(x[beyond], y[beyond], z[beyond], lower - r_max, upper + r_max)]
        is_candidate = decide_all.copy()
        is_candidate[beyond] = True
        candidates = np.flatnonzero(is_candidate)
        decide = decide_all[candidates]
        cx, cy, cz = x[candidates], y[candidates], z[candidates]
        dist = np.sqrt(cx * cx + cy * cy + cz * cz)
        if cfg.outlier_search == "open3d":
            iso = _isolated_open3d(np.stack([cx, cy, cz], axis=1), dist, decide, cfg)
        else:
            if pts.dtype == np.float32:  # exact in float32, so the window pass may run in float32
                cx, cy, cz = (c.astype(np.float32) for c in (cx, cy, cz))
            iso = isolated_spherical(cx, cy, cz, dist, decide, cfg, compiled=False)
        reason[candidates[iso]] = 1 + REASONS.index("outlier")  # only points to decide can be isolated
    return DenoiseResult(reason == KEPT, reason)


def _per_point_origin_tests(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, files: np.ndarray, origin: np.ndarray, reach2: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """(N,) squared distance of each point to its sweep's sensor (``origin[files]``, (F, 3)) and whether it
    is within ``reach2[files]`` of it. Aggregated sweeps come file by file, so the usual case works on
    one slice per file with scalar origins; any other order gathers the origins per point (the same
    float64 arithmetic, so the same values)."""
    n = len(files)
    if n and np.all(files[1:] >= files[:-1]):
        bounds = np.searchsorted(files, np.arange(int(files[-1]) + 2))
        own2, reach = np.empty(n), np.empty(n, bool)
        for f in range(int(files[-1]) + 1):
            s, e = bounds[f], bounds[f + 1]
            if s == e:
                continue
            d = own2[s:e]
            np.subtract(x[s:e], origin[f, 0], out=d)
            d *= d
            for c, o in ((y, origin[f, 1]), (z, origin[f, 2])):
                t = c[s:e] - o
                t *= t
                d += t
            np.less_equal(d, reach2[f], out=reach[s:e])
        return own2, reach
    own2 = (x - np.take(origin[:, 0], files)) ** 2
    own2 += (y - np.take(origin[:, 1], files)) ** 2
    own2 += (z - np.take(origin[:, 2], files)) ** 2
    return own2, own2 <= np.take(reach2, files)


def _in_box(x: np.ndarray, y: np.ndarray, z: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The half-open box test ``lower <= p < upper`` on coordinate columns (NaN is outside)."""
    inside = (x >= lower[0]) & (x < upper[0])
    inside &= (y >= lower[1]) & (y < upper[1])
    inside &= (z >= lower[2]) & (z < upper[2])
    return inside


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
    compiled = lidar_kernels.AVAILABLE if compiled is None else compiled
    num_elev = int(np.pi / row_step) + 2
    if compiled:
        keys, elevation, azimuth = lidar_kernels.spherical_keys(x, y, z, dist, row_step, _NEAR, num_elev, _AZIMUTH_BITS)
        order, keys = sorted_order(keys, True)
        return lidar_kernels.isolated_sorted(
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
