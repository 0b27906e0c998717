"""What prep knows about a camera image besides its colours, in the form `tacocc_prep.sky.sky_mask` takes.

- ``horizon_rows``: per image column, the row below which every ray points more than ``margin_deg``
  below the horizontal plane of the vehicle. On a road nothing down there is sky; the margin leaves
  room for the vehicle's pitch, a crest ahead and calibration error.
- ``lidar_pixels``: the lidar returns that land in the image, as pixel coordinates. Every pixel a
  return hits is a surface, whichever of the aggregated sweeps it came from, except a return of an
  earlier sweep where the keyframe's own sweep sees through (``seen_through``): a vehicle that has
  moved on since, whose old returns would otherwise fall on the sky behind where it was.
- ``miss_pixels``: the directions in which the keyframe's own sweep got no return at all, as pixels: its
  beams passed there and found nothing within range. Only beams at or above the horizontal count (a
  beam pointing down meets the road well within range, so its misses are dropouts on dark or specular
  surfaces); above the top beam the lidar says nothing.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional, Tuple

import numpy as np

from tacocc.errors import DataError
from tacocc.geometry import invert_transform

from .lidar.sensor import LidarSensor

HORIZON_MARGIN_DEG = 3.0  # rays at most this far below the vehicle's horizontal plane may still be sky
MIN_DEPTH = 0.5  # metres in front of the camera: nearer returns say nothing about the sky
MISS_MIN_ELEVATION_DEG = -0.5  # a miss of a beam pointing lower than this (lidar frame) is a dropout
MISS_RUN_BINS = 2  # a missed bin counts when this many bins on either side along its beam are missed too
MISS_ABOVE_GROUND_M = 1.0  # the return below a missed bin stands this high above the road ...
MISS_RANGE_BEHIND_M = 10.0  # ... this much nearer than the sensor's range (so the beam passed on that far)
MISS_RANGE_M = 100.0  # a missed direction is projected this far out (beyond the range of the lidars read)


class CameraEvidence(NamedTuple):
    """What ``prep_evidence`` gives one camera image (``tacocc_prep.sky.sky_masks`` takes each field)."""

    horizon_rows: np.ndarray  # (W,) float64, ``horizon_rows``
    lidar_pixels: np.ndarray  # (M, 2) float32 pixel (u, v) of the returns
    miss_pixels: Optional[np.ndarray]  # (K, 2) float32 pixel (u, v) of the missed directions; None: unknown


def horizon_rows(
    K: np.ndarray, camera_to_ego: np.ndarray, width: int, height: int, margin_deg: float = HORIZON_MARGIN_DEG
) -> np.ndarray:
    """(width,) float64: for each pixel column u, the largest row v (pixel centres at v + 0.5) whose
    ray still points at most ``margin_deg`` below the horizontal plane of the ego frame (z up); rows
    below it point lower. ``K`` (3, 3) belongs to the image of ``width`` x ``height``;
    ``camera_to_ego`` (4, 4) or (3, 3): camera (x right, y down, z forward) -> ego. A column whose rays
    all point lower gets -1, one whose rays never do gets ``height``.

    Solved per column in closed form: the ray d = (p, q, 1) with p = (u - cx) / fx and q = (v - cy) / fy
    has elevation asin(r3 . d / |d|), r3 the ego z row of the rotation; elevation = -margin is a
    quadratic in q.
    """
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(camera_to_ego, dtype=np.float64)[:3, :3]
    if K.shape != (3, 3) or abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or K[2, 2] != 1:
        raise DataError(None, f"horizon_rows: K must be a (3, 3) pinhole matrix without skew, got {K.tolist()}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    p = (np.arange(width) + 0.5 - cx) / fx
    A = R[2, 0] * p + R[2, 2]  # ego z of the ray at q = 0 ...
    B = R[2, 1]  # ... and its change with q
    s = np.sin(np.deg2rad(-margin_deg))
    qa = B * B - s * s
    qb = 2 * A * B
    qc = A * A - s * s * (p * p + 1)
    rows = np.full(width, np.nan)
    disc = qb * qb - 4 * qa * qc
    ok = disc >= 0
    if abs(qa) > 1e-12:
        for sign in (-1.0, 1.0):
            q = (-qb + sign * np.sqrt(np.where(ok, disc, 0.0))) / (2 * qa)
            root = ok & (np.sign(A + B * q) == np.sign(s)) & np.isnan(rows)
            rows[root] = (q * fy + cy - 0.5)[root]
    # the elevation of a column's rays falls with v when B < 0 (a camera the right way up)
    # the sines of the top and bottom rows' elevations against the limit's (the arcsine is monotone)
    top = _elevation_sine(A, B, p, (0.5 - cy) / fy)
    bottom = _elevation_sine(A, B, p, (height - 0.5 - cy) / fy)
    all_low, none_low = np.maximum(top, bottom) < s, np.minimum(top, bottom) >= s
    rows[none_low] = height
    rows[all_low] = -1.0
    rows[np.isnan(rows)] = height  # a camera on its side: no constraint rather than a wrong one
    return np.clip(np.floor(rows), -1.0, float(height))


@functools.lru_cache(maxsize=64)
def _horizon_of(K: bytes, camera_to_ego: bytes, width: int, height: int, margin_deg: float) -> np.ndarray:
    rows = horizon_rows(
        np.frombuffer(K).reshape(3, 3), np.frombuffer(camera_to_ego).reshape(4, 4), width, height, margin_deg
    )
    rows.flags.writeable = False
    return rows


def _rig_horizon(K: np.ndarray, camera_to_ego: np.ndarray, width: int, height: int, margin_deg: float) -> np.ndarray:
    """``horizon_rows``, worked out once per camera pose (the same bytes in, the same rows out). Where a
    camera fires with the lidar (KITTI) a rig's cameras keep their pose from keyframe to keyframe; a
    nuScenes camera fires tens of milliseconds after the lidar and the vehicle moves in between, so its
    pose in the keyframe's ego frame, and the key, change every keyframe (a miss costs a hash of 200
    bytes)."""
    K = np.ascontiguousarray(K, dtype=np.float64)
    T = np.ascontiguousarray(camera_to_ego, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        return horizon_rows(K, T, width, height, margin_deg)
    return _horizon_of(K.tobytes(), T.tobytes(), int(width), int(height), float(margin_deg)).copy()


def _elevation_sine(A: np.ndarray, B: float, p: np.ndarray, q: float) -> np.ndarray:
    """(W,) the sine of the elevation of the rays (p, q, 1): their ego z ``A + B q`` over their length."""
    return (A + B * q) / np.sqrt(p * p + (q * q + 1.0))


def lidar_pixels(
    points: np.ndarray, lidar_to_image: np.ndarray, width: int, height: int, min_depth: float = MIN_DEPTH
) -> np.ndarray:
    """(N, >=3) points in the lidar frame and the (4, 4) lidar -> image matrix (pixel u, v times depth,
    then depth) -> (M, 2) float32 pixel coordinates of the points at least ``min_depth`` in front of the
    camera that land inside the ``width`` x ``height`` image (float32 arithmetic: a pixel's worth of
    precision is all a mask needs)."""
    M = np.asarray(lidar_to_image, dtype=np.float32)
    pts = np.asarray(points)[:, :3]
    if pts.dtype != np.float32 or not pts.flags.c_contiguous:
        pts = np.ascontiguousarray(pts, dtype=np.float32)
    uvw = pts @ M[:3, :3].T
    uvw += M[:3, 3]
    front = uvw[:, 2] >= min_depth
    uvw = uvw[front]
    u = uvw[:, 0] / uvw[:, 2]
    v = uvw[:, 1] / uvw[:, 2]
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return np.stack([u[inside], v[inside]], axis=1)


def camera_evidence(
    points: np.ndarray,
    K: np.ndarray,
    lidar_to_camera: np.ndarray,
    lidar_to_ego: np.ndarray,
    width: int,
    height: int,
    margin_deg: float = HORIZON_MARGIN_DEG,
):
    """(horizon_rows (width,), lidar_pixels (M, 2)) for one camera image of ``width`` x ``height``: ``K``
    (3, 3) its intrinsics, ``lidar_to_camera`` (4, 4), ``lidar_to_ego`` (4, 4) the keyframe lidar's
    calibration (the ego frame is level: z up) and ``points`` (N, >=3) in the keyframe lidar frame."""
    return keyframe_evidence(points, [K], [lidar_to_camera], lidar_to_ego, width, height, margin_deg)[0]


def keyframe_evidence(
    points: np.ndarray,
    Ks,
    lidars_to_camera,
    lidar_to_ego: np.ndarray,
    width: int,
    height: int,
    margin_deg: float = HORIZON_MARGIN_DEG,
):
    """``camera_evidence`` of several cameras of one moment: [(horizon_rows, lidar_pixels)] per camera,
    the points taken to all the cameras in one matrix product."""
    T = np.asarray(lidar_to_ego, dtype=np.float64)
    mats = []
    out = []
    for K, l2c in zip(Ks, lidars_to_camera):
        K = np.asarray(K, dtype=np.float64)
        l2c = np.asarray(l2c, dtype=np.float64)
        out.append(horizon_rows(K, T @ invert_transform(l2c), width, height, margin_deg))
        mats.append(K @ l2c[:3, :4])  # (3, 4): lidar -> pixel u, v times depth, depth
    pts = np.asarray(points)[:, :3]
    if pts.dtype != np.float32 or not pts.flags.c_contiguous:
        pts = np.ascontiguousarray(pts, dtype=np.float32)
    M = np.concatenate(mats).astype(np.float32)  # (3 C, 4)
    uvw = pts @ M[:, :3].T
    uvw += M[:, 3]
    pixels = []
    for c in range(len(mats)):
        depth = uvw[:, 3 * c + 2]
        front = np.flatnonzero(depth >= MIN_DEPTH)
        d = depth[front]
        u = uvw[front, 3 * c] / d
        v = uvw[front, 3 * c + 1] / d
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        pixels.append(np.stack([u[inside], v[inside]], axis=1))
    return [(hr, px) for hr, px in zip(out, pixels)]


SEEN_THROUGH_MARGIN_M = 1.0  # the keyframe's return lies this much farther (plus 5% of the range) ...
SEEN_THROUGH_MARGIN_FRAC = 0.05


def direction_bins(sensor: LidarSensor):
    """The direction bins of ``seen_through``: (n_el + 1,) the sines of the elevation bins' bounds (one
    per beam, centred on the beams) and (n_az,) twice, the cosines and sines of the azimuth bins' lower
    bounds (twice the sensor's azimuth step wide, from -pi)."""
    step = sensor.beam_step_rad
    lo = np.deg2rad(sensor.elevation_min_deg)
    el_bounds = np.sin(lo + (np.arange(sensor.beams + 1) - 0.5) * step)
    n_az = max(8, int(round(2 * np.pi / (2 * sensor.azimuth_step_rad))))
    theta = -np.pi + np.arange(n_az) * (2 * np.pi / n_az)
    return el_bounds, np.cos(theta), np.sin(theta)


def _bins_numpy(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, el_bounds: np.ndarray, az_cos: np.ndarray, az_sin: np.ndarray
):
    """The direction bins of ``sky_kernels.sky_usable`` for float64 directions, whole arrays: (elevation
    bin, -1 outside; azimuth bin). Only elementary arithmetic decides (a direction on a bound goes the same way in both)."""
    r = np.sqrt(x * x + y * y + z * z)
    s = np.divide(z, r, out=np.zeros_like(r), where=r > 0)
    n_el = len(el_bounds) - 1
    e = np.searchsorted(el_bounds, s, side="right") - 1
    e[~((s >= el_bounds[0]) & (s < el_bounds[n_el]))] = -1
    n_az = len(az_cos)
    k = np.floor((np.arctan2(y, x) + np.pi) * (n_az / (2 * np.pi))).astype(np.int64) % n_az
    down = az_cos[k] * y - az_sin[k] * x < 0
    k1 = (k + 1) % n_az
    up = ~down & (az_cos[k1] * y - az_sin[k1] * x >= 0)
    k = np.where(down, (k - 1) % n_az, np.where(up, k1, k))
    return e, k, r


def _range_image(e: np.ndarray, a: np.ndarray, r: np.ndarray, keyframe: np.ndarray, n_el: int, n_az: int) -> np.ndarray:
    """(n_el, n_az) float64: per direction bin the range of the nearest ``keyframe`` point (its bins ``e``,
    -1 outside, and ``a``, its range ``r``), inf where none lies."""
    nearest = np.full(n_el * n_az, np.inf)
    k = keyframe & (e >= 0)
    np.minimum.at(nearest, e[k] * n_az + a[k], r[k])
    return nearest.reshape(n_el, n_az)


def _seen_through_numpy(
    pts64: np.ndarray,
    keyframe: np.ndarray,
    query: np.ndarray,
    bins,
    margin_frac: float = SEEN_THROUGH_MARGIN_FRAC,
    margin_m: float = SEEN_THROUGH_MARGIN_M,
) -> Tuple[np.ndarray, np.ndarray]:
    """(N,) bool: the ``query`` points whose direction bin and the two beside it hold no ``keyframe``
    return nearer than the point's range plus ``margin_m`` and ``margin_frac`` of it (float64
    arithmetic, as the kernel's); and the keyframe's range image (``_range_image``)."""
    el_bounds, az_cos, az_sin = bins
    n_el, n_az = len(el_bounds) - 1, len(az_cos)
    e, a, r = _bins_numpy(pts64[:, 0], pts64[:, 1], pts64[:, 2], el_bounds, az_cos, az_sin)
    nearest = _range_image(e, a, r, keyframe, n_el, n_az)
    near3 = np.minimum(np.minimum(nearest, np.roll(nearest, 1, axis=1)), np.roll(nearest, -1, axis=1))
    out = np.zeros(len(pts64), bool)
    q = np.flatnonzero(query & (e >= 0))
    out[q] = near3[e[q], a[q]] > r[q] * (1.0 + margin_frac) + margin_m
    return out, nearest


def seen_through(points: np.ndarray, from_keyframe: np.ndarray, sensor: LidarSensor) -> np.ndarray:
    """(N,) bool: the returns of earlier sweeps that the keyframe's own sweep sees through.

    ``points`` (N, >=3) aggregated in the keyframe lidar frame; ``from_keyframe`` (N,) bool marks the
    keyframe sweep's own. The keyframe's returns are binned by direction (``direction_bins``: the
    sensor's beam step in elevation, twice its azimuth step around); an earlier return inside the
    sensor's vertical field of view is seen through when, in its bin and the two beside it, the
    keyframe has no return nearer than its range plus 1 m and 5%: the keyframe's beams pass where it
    was (a vehicle that moved, or a surface the keyframe's beams missed, which the sky mask can spare).
    Elsewhere (above the top beam, below the bottom one) nothing is known and the return is kept."""
    pts = np.asarray(points)[:, :3].astype(np.float64)
    kf = np.asarray(from_keyframe, bool)
    if kf.all() or not kf.any():
        return np.zeros(len(pts), bool)
    return _seen_through_numpy(pts, kf, ~kf, direction_bins(sensor))[0]


def sky_relevant_points(
    points: np.ndarray,
    lidar_to_ego: np.ndarray,
    ground_z: float = 0.0,
    camera_height: float = 1.5,
    margin_deg: float = HORIZON_MARGIN_DEG,
) -> np.ndarray:
    """The (M, 3) float32 x, y, z of the (N, >=3) lidar-frame points a sky mask can use: those that a
    camera ``camera_height`` above the road (``ground_z`` in the ego frame) sees above its horizon
    ``margin_deg`` (plus a degree and 0.3 m of slack for pitch and the cameras' spread). The others
    project where nothing is sky anyway, and they are most of the returns (the road around the vehicle)."""
    T = np.asarray(lidar_to_ego, dtype=np.float32)
    pts = np.asarray(points)[:, :3]
    if pts.dtype != np.float32:
        pts = pts.astype(np.float32)
    e = pts @ T[:3, :3].T
    e += T[:3, 3]
    rho = np.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1])
    slope = np.float32(np.tan(np.deg2rad(margin_deg + 1.0)))
    keep = e[:, 2] - np.float32(ground_z) >= np.float32(camera_height - 0.3) - slope * rho
    return np.ascontiguousarray(pts[keep])


def camera_height(lidar_to_ego: np.ndarray, lidars_to_camera, ground_z: float = 0.0) -> float:
    """The lowest camera's height above the road (``ground_z`` in the ego frame), from the keyframe
    lidar's calibration and each camera's lidar -> camera transform; 1.5 m without cameras."""
    T = np.asarray(lidar_to_ego, dtype=np.float64)
    heights = [(T @ invert_transform(np.asarray(c, dtype=np.float64)))[2, 3] - ground_z for c in lidars_to_camera]
    return float(min(heights)) if heights else 1.5


def miss_directions(
    nearest: np.ndarray,
    sensor: LidarSensor,
    to_ego: Optional[np.ndarray] = None,
    ground_z: float = 0.0,
    min_elevation_deg: float = MISS_MIN_ELEVATION_DEG,
) -> np.ndarray:
    """(K, 3) float64 unit vectors (lidar frame) through the centres of the direction bins
    (``direction_bins``) that the keyframe's range image ``nearest`` (n_el, n_az; inf: no return) leaves
    empty, of the beams at or above ``min_elevation_deg``, in runs of ``MISS_RUN_BINS`` on either side
    along the beam (a dropout on a wall is a bin or two, the sky a run).

    With the lidar's pose ``to_ego`` (4, 4) and the road's height ``ground_z`` (ego frame), a bin also
    needs the highest return below it in its azimuth column to stand ``MISS_ABOVE_GROUND_M`` above the
    road and ``MISS_RANGE_BEHIND_M`` within the sensor's range: the beams then passed over a roofline
    or a treetop, and nothing rises behind it within range. Above a facade at the limit of the range
    (its returns higher up are lost) or the road (a black wall standing on it returns nothing) a miss
    says nothing."""
    from . import sky_kernels
    from .lidar import compiled as numba_switch

    n_el, n_az = nearest.shape
    el = np.deg2rad(sensor.elevation_min_deg) + np.arange(n_el) * sensor.beam_step_rad
    theta = -np.pi + (np.arange(n_az) + 0.5) * (2 * np.pi / n_az)
    args = (
        np.ascontiguousarray(nearest, dtype=np.float64),
        el,
        theta,
        None if to_ego is None else np.asarray(to_ego, dtype=np.float64),
        float(ground_z),
        float(np.deg2rad(min_elevation_deg)),
        float(sensor.max_range_m - MISS_RANGE_BEHIND_M),
    )
    run = sky_kernels.missed_runs(*args) if numba_switch.AVAILABLE else missed_runs_numpy(*args)
    e, k = np.nonzero(run)
    c = np.cos(el[e])
    return np.stack([c * np.cos(theta[k]), c * np.sin(theta[k]), np.sin(el[e])], axis=1)


def missed_runs_numpy(
    nearest: np.ndarray,
    el: np.ndarray,
    theta: np.ndarray,
    to_ego: Optional[np.ndarray],
    ground_z: float,
    min_elevation: float,
    max_range: float,
) -> np.ndarray:
    """(n_el, n_az) bool, the bins ``miss_directions`` keeps, in whole-array steps (the numpy twin of
    ``sky_kernels.missed_runs``): ``el`` (n_el,) and ``theta`` (n_az,) the bins' centre elevations and
    azimuths (radians), ``min_elevation`` in radians, ``max_range`` the sensor's range less
    ``MISS_RANGE_BEHIND_M``."""
    n_el, n_az = nearest.shape
    empty = np.isinf(nearest)
    run = empty.copy()
    for shift in range(1, MISS_RUN_BINS + 1):
        run &= np.roll(empty, shift, axis=1) & np.roll(empty, -shift, axis=1)
    run &= (el >= min_elevation)[:, None]
    if to_ego is not None:
        # the highest return at or below each bin in its column (bins are ordered by elevation, lowest first)
        below = np.maximum.accumulate(np.where(empty, -1, np.arange(n_el)[:, None]), axis=0)
        below = np.vstack([np.full((1, n_az), -1), below[:-1]])
        cols = np.broadcast_to(np.arange(n_az), (n_el, n_az))
        j = np.maximum(below, 0)
        r = nearest[j, cols]
        r = np.where(np.isfinite(r), r, 0.0)
        T = to_ego
        c = np.cos(el)[j]
        z = T[2, 0] * r * c * np.cos(theta)[None, :] + T[2, 1] * r * c * np.sin(theta)[None, :]
        z = z + T[2, 2] * r * np.sin(el)[j] + T[2, 3] - ground_z
        run &= (below >= 0) & (z >= MISS_ABOVE_GROUND_M) & (r <= max_range)
    return run


def prep_evidence(
    points: np.ndarray,
    Ks,
    lidars_to_camera,
    lidar_to_ego: np.ndarray,
    ground_z: float,
    width: int,
    height: int,
    margin_deg: float = HORIZON_MARGIN_DEG,
    compiled: Optional[bool] = None,
    surfaces: Optional[np.ndarray] = None,
    from_keyframe: Optional[np.ndarray] = None,
    sensor: Optional[LidarSensor] = None,
):
    """What prep passes to ``tacocc_prep.sky.sky_masks`` for the cameras of one keyframe (each ``width`` x
    ``height``): [(horizon_rows, lidar_pixels)], from the aggregated ``points`` (N, >=3) (keyframe lidar
    frame) that the lowest camera can see above its horizon (``sky_relevant_points``' test) projected
    into every camera. ``surfaces`` ((N,) bool, default all): the returns to use
    (``DenoiseResult.surface_returns``). With ``from_keyframe`` ((N,) bool, the keyframe sweep's own
    returns) and the ``sensor``, the earlier sweeps' returns the keyframe sees through
    (``seen_through``) are left out. ``compiled``: one numba loop (``tacocc_prep.sky_kernels.sky_pixels``;
    default where numba imports) or its numpy twin ``sky_pixels_numpy``; the same pixels.

    Returns one ``CameraEvidence`` per camera; its ``miss_pixels`` (the keyframe's missed directions,
    ``miss_directions``, ``MISS_RANGE_M`` out) only with ``from_keyframe`` and the ``sensor``, else None."""
    from . import sky_kernels
    from .lidar import compiled as numba_switch

    T = np.asarray(lidar_to_ego, dtype=np.float64)
    horizons, mats = [], []
    for K, l2c in zip(Ks, lidars_to_camera):
        K = np.asarray(K, dtype=np.float64)
        l2c = np.asarray(l2c, dtype=np.float64)
        horizons.append(_rig_horizon(K, T @ invert_transform(l2c), width, height, margin_deg))
        mats.append(K @ l2c[:3, :4])
    if not mats:
        return []
    height_above = camera_height(T, lidars_to_camera, ground_z)
    compiled = numba_switch.AVAILABLE if compiled is None else compiled
    misses = [None] * len(mats)
    if from_keyframe is not None and sensor is not None:
        use, nearest = _usable(
            points, surfaces, np.asarray(from_keyframe, bool), T, ground_z, height_above, margin_deg, sensor, compiled
        )
        far = MISS_RANGE_M * miss_directions(nearest, sensor, T, ground_z)
        misses = [lidar_pixels(far, np.vstack([M, (0.0, 0.0, 0.0, 1.0)]), width, height) for M in mats]
    else:
        use = None if surfaces is None else np.flatnonzero(surfaces)
    clear = height_above - 0.3
    slope = float(np.tan(np.deg2rad(margin_deg + 1.0)))
    args = (T[:3], ground_z, clear, slope, np.stack(mats), MIN_DEPTH, width, height)
    if compiled:  # the loop reads the rows it is given in place
        pixels = sky_kernels.sky_pixels(np.asarray(points), *args, rows=use)
    else:
        pixels = sky_pixels_numpy(np.asarray(points) if use is None else np.take(points, use, axis=0), *args)
    return [CameraEvidence(*e) for e in zip(horizons, pixels, misses)]


def _usable(
    points: np.ndarray,
    surfaces: Optional[np.ndarray],
    from_keyframe: np.ndarray,
    T: np.ndarray,
    ground_z: float,
    height: float,
    margin_deg: float,
    sensor: LidarSensor,
    compiled: bool,
) -> Tuple[np.ndarray, np.ndarray]:
    """(M,) indices of the ``surfaces`` the sky mask can use (the relevance test ``sky_pixels`` makes:
    most returns are the road around the vehicle) less the earlier ones the keyframe sees through,
    looked up for those only (the keyframe's own surfaces all make its range image); and that range
    image (n_el, n_az)."""
    from . import sky_kernels

    n = len(points)
    surfaces = np.ones(n, bool) if surfaces is None else np.asarray(surfaces, bool)
    keyframe = from_keyframe & surfaces
    check = bool(keyframe.any() and not keyframe.all())
    args = (
        np.asarray(points),
        surfaces,
        from_keyframe,
        T[:3],
        ground_z,
        height - 0.3,
        float(np.tan(np.deg2rad(margin_deg + 1.0))),
    ) + direction_bins(sensor)
    run = sky_kernels.sky_usable if compiled else sky_usable_numpy
    use, nearest = run(*args, SEEN_THROUGH_MARGIN_FRAC, SEEN_THROUGH_MARGIN_M, check)
    return np.flatnonzero(use), nearest


def sky_usable_numpy(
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
) -> Tuple[np.ndarray, np.ndarray]:
    """The numpy twin of ``sky_kernels.sky_usable``: (N,) bool, the relevant ``surfaces`` less, where
    ``check``, the earlier returns the keyframe sees through (``seen_through``'s rule); and the
    keyframe's range image (n_el, n_az), inf where its surface returns leave a direction bin empty."""
    use = sky_relevant_numpy(points, to_ego, ground, clear, slope) & surfaces
    kf = from_keyframe & surfaces
    bins = (el_bounds, az_cos, az_sin)
    if not check:
        pts = np.asarray(points)[kf, :3].astype(np.float64)
        e, a, r = _bins_numpy(pts[:, 0], pts[:, 1], pts[:, 2], *bins)
        return use, _range_image(e, a, r, np.ones(len(pts), bool), len(el_bounds) - 1, len(az_cos))
    look = np.flatnonzero(kf | (use & ~from_keyframe))
    pts = np.asarray(points)[look, :3].astype(np.float64)
    through, nearest = _seen_through_numpy(pts, kf[look], ~kf[look], bins, margin_frac, margin_m)
    use[look[through]] = False
    return use, nearest


def sky_relevant_numpy(points: np.ndarray, to_ego: np.ndarray, ground: float, clear: float, slope: float) -> np.ndarray:
    """The numpy twin of the relevance test in ``sky_kernels.sky_usable`` and ``sky_pixels`` (float64
    arithmetic in the same order): (N,) bool, the points above the horizon line, ``sky_pixels_numpy``'s test."""
    T = np.asarray(to_ego, dtype=np.float64)
    x, y, z = (np.asarray(points[:, a], dtype=np.float64) for a in range(3))
    e = [T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3] for r in range(3)]
    return e[2] - ground >= clear - slope * np.sqrt(e[0] * e[0] + e[1] * e[1])


def sky_pixels_numpy(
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
    """The numpy twin of ``sky_kernels.sky_pixels`` (float64 arithmetic in the same order)."""
    T = np.asarray(to_ego, dtype=np.float64)
    x, y, z = (np.asarray(points[:, a], dtype=np.float64) for a in range(3))
    e = [T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3] for r in range(3)]
    keep = e[2] - ground >= clear - slope * np.sqrt(e[0] * e[0] + e[1] * e[1])
    x, y, z = x[keep], y[keep], z[keep]
    out = []
    for M in np.asarray(mats, dtype=np.float64):
        d = M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3]
        front = d >= min_depth
        xf, yf, zf, df = x[front], y[front], z[front], d[front]
        u = (M[0, 0] * xf + M[0, 1] * yf + M[0, 2] * zf + M[0, 3]) / df
        v = (M[1, 0] * xf + M[1, 1] * yf + M[1, 2] * zf + M[1, 3]) / df
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        out.append(np.stack([u[inside], v[inside]], axis=1).astype(np.float32))
    return out
