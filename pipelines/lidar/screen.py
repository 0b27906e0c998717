"""Screen: the cheap tests of denoise (steps 1-5 of ``REASONS``), in one pass.

A point is dropped for the first of these that holds:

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

Step 6 (``outlier``, ``denoise.py``) judges only the survivors, and its neighbours are the survivors of
steps 1-4 inside the range grown by the largest radius (so points at the grid's border keep their
outside neighbours): the screen returns those as candidates. Steps 2-3 use that the transforms are
rigid: the distance to a sweep's sensor is the distance to its origin in the keyframe frame, and only
points within reach of the ego box (the farthest box corner from that sensor) are carried into the
sweep's ego frame. ``screen_points`` is the numba loop, ``screen_points_numpy`` its twin (the same
float64 arithmetic in the same order, so the same reasons).
"""

from __future__ import annotations

import math
from typing import Tuple

import numpy as np

from tacocc.geometry import invert_transform

from .compiled import _jit
from .config import LidarConfig

REASONS = ("non_finite", "too_close", "ego", "below_ground", "out_of_range", "outlier")
KEPT = 0  # reason code of a kept point; reason i + 1 is REASONS[i]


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
    lx, ly, lz, ux, uy, uz = lower[0], lower[1], lower[2], upper[0], upper[1], upper[2]
    gx0, gy0, gz0 = grown_lower[0], grown_lower[1], grown_lower[2]
    gx1, gy1, gz1 = grown_upper[0], grown_upper[1], grown_upper[2]
    cur = -1
    ox = oy = oz = r2 = 0.0
    t00 = t01 = t02 = t03 = t10 = t11 = t12 = t13 = t20 = t21 = t22 = t23 = 0.0
    for i in range(n):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            reason[i] = non_finite
            continue
        f = files[i]
        if f != cur:  # the sweep's origin, reach and transform in locals: a sweep's points come as one run
            cur = f
            ox, oy, oz, r2 = origin[f, 0], origin[f, 1], origin[f, 2], reach2[f]
            t00, t01, t02, t03 = to_ego[f, 0, 0], to_ego[f, 0, 1], to_ego[f, 0, 2], to_ego[f, 0, 3]
            t10, t11, t12, t13 = to_ego[f, 1, 0], to_ego[f, 1, 1], to_ego[f, 1, 2], to_ego[f, 1, 3]
            t20, t21, t22, t23 = to_ego[f, 2, 0], to_ego[f, 2, 1], to_ego[f, 2, 2], to_ego[f, 2, 3]
        d = x - ox
        own2 = d * d
        t = y - oy
        own2 += t * t
        t = z - oz
        own2 += t * t
        if own2 < min_range2:
            reason[i] = too_close
            continue
        e0 = t00 * x + t01 * y + t02 * z + t03
        e1 = t10 * x + t11 * y + t12 * z + t13
        e2 = t20 * x + t21 * y + t22 * z + t23
        if (
            own2 <= r2
            and box_lo[0] <= e0 <= box_hi[0]
            and box_lo[1] <= e1 <= box_hi[1]
            and box_lo[2] <= e2 <= box_hi[2]
        ):
            reason[i] = ego
            continue
        if e2 < ground_z - (ghost_margin + ghost_slope * math.sqrt(e0 * e0 + e1 * e1)):
            reason[i] = below_ground
            continue
        if lx <= x < ux and ly <= y < uy and lz <= z < uz:
            candidate[i] = True
            continue
        reason[i] = out_of_range
        candidate[i] = gx0 <= x < gx1 and gy0 <= y < gy1 and gz0 <= z < gz1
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
    """Steps 1-5 of the denoiser in one pass over (N, >=3) ``points``: (N,) uint8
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


def screen(
    points: np.ndarray,
    cfg: LidarConfig,
    files: np.ndarray,
    to_key: np.ndarray,
    calib: np.ndarray,
    grow: float,
    compiled: bool,
) -> Tuple[np.ndarray, np.ndarray]:
    """Steps 1-5 on (N, >=3) ``points`` in the keyframe lidar frame: (N,) uint8 reasons (0 kept, else
    ``1 + REASONS.index(why)``) and (N,) bool outlier-search candidates (kept, or out of range but within
    ``grow`` metres of the range). ``files`` (N,) the sweep of each point, ``to_key`` (F, 4, 4) each
    sweep's sensor -> the keyframe's sensor, ``calib`` (F, 4, 4) each sweep's sensor -> its ego frame.
    ``compiled``: the numba loop or numpy; the same result."""
    num_files = len(calib)
    lo, hi = ego_box(cfg)
    corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), axis=-1).reshape(-1, 3)
    reach2 = (((corners[None] - calib[:, None, :3, 3]) ** 2).sum(axis=-1).max(axis=1)) * (1 + 1e-9) + 1e-9
    lower, upper = np.asarray(cfg.pc_range[:3], dtype=np.float64), np.asarray(cfg.pc_range[3:], dtype=np.float64)
    if not compiled:
        return screen_points_numpy(points, files, to_key, calib, lo, hi, reach2, cfg, lower, upper, grow)
    to_ego = np.stack([(calib[f] @ invert_transform(to_key[f]))[:3] for f in range(num_files)])
    codes = tuple(1 + REASONS.index(why) for why in ("non_finite", "too_close", "ego", "below_ground", "out_of_range"))
    return screen_points(
        points,
        files,
        to_key[:, :3, 3],
        reach2,
        to_ego,
        lo,
        hi,
        cfg.min_range,
        lower,
        upper,
        lower - grow,
        upper + grow,
        codes,
        (cfg.ground_z, cfg.ghost_margin, cfg.ghost_slope),
    )


def screen_points_numpy(
    pts: np.ndarray,
    files: np.ndarray,
    to_key: np.ndarray,
    calib: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    reach2: np.ndarray,
    cfg: LidarConfig,
    lower: np.ndarray,
    upper: np.ndarray,
    grow: float,
) -> Tuple[np.ndarray, np.ndarray]:
    """The numpy twin of ``screen_points``, in whole-array steps: (N,) uint8 reasons and (N,) bool
    candidates. ``lo, hi`` the ego box, ``reach2`` (F,) its squared reach from each sweep's sensor."""
    n = len(pts)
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

    # Neighbour candidates: survivors of steps 1-4 inside the range grown by the largest radius.
    is_candidate = reason == KEPT
    beyond = np.flatnonzero(reason == 1 + REASONS.index("out_of_range"))
    is_candidate[beyond[_in_box(x[beyond], y[beyond], z[beyond], lower - grow, upper + grow)]] = True
    return reason, is_candidate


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
