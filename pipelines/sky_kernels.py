"""The compiled loops of the sky mask's evidence (``sky_evidence.py`` holds their numpy twins): the returns
a camera sees above its horizon, in pixels, less those the keyframe sees through.

They run where numba imports and ``TACOCC_NUMBA`` is not ``0`` (``tacocc_prep.lidar.compiled.AVAILABLE``,
the switch of the lidar stages) and return what the twins return: float64 arithmetic in the same order.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np

from .lidar.compiled import _jit, fast_atan2
from .sky_evidence import MISS_ABOVE_GROUND_M, MISS_RUN_BINS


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
    # a lookup table on the elevation's sine guesses each bin to within one (its cells are a 64th of a
    # bin or finer: sines of elevations below 60 degrees), and the bounds' own sides (elementary
    # arithmetic, as the twin's) decide; the table replaces an atan2 per return
    el_lo = 0.5 * (math.asin(el_bounds[0]) + math.asin(el_bounds[1]))
    el_step = (math.asin(el_bounds[n_el]) - math.asin(el_bounds[0])) / n_el
    n_lut = 128 * n_el
    s_lo = el_bounds[0]
    lut_scale = n_lut / (el_bounds[n_el] - el_bounds[0])
    guess = np.empty(n_lut, np.int64)
    for j in range(n_lut):
        sj = s_lo + (j + 0.5) / lut_scale
        guess[j] = min(max(int(math.floor((math.asin(sj) - el_lo) / el_step + 0.5)), 0), n_el - 1)
    for i in range(n):
        if not surfaces[i]:
            continue
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        e0 = to_ego[0, 0] * x + to_ego[0, 1] * y + to_ego[0, 2] * z + to_ego[0, 3]
        e1 = to_ego[1, 0] * x + to_ego[1, 1] * y + to_ego[1, 2] * z + to_ego[1, 3]
        e2 = to_ego[2, 0] * x + to_ego[2, 1] * y + to_ego[2, 2] * z + to_ego[2, 3]
        use[i] = e2 - ground >= clear - slope * math.sqrt(e0 * e0 + e1 * e1)
        if not (from_keyframe[i] or (check and use[i])):
            continue
        r = math.sqrt(x * x + y * y + z * z)
        s = z / r if r > 0 else 0.0
        if not (s >= el_bounds[0] and s < el_bounds[n_el]):
            continue
        e = guess[min(max(int((s - s_lo) * lut_scale), 0), n_lut - 1)]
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
        return use, nearest
    for i in range(n):
        c = cell[i]
        if c < 0:
            continue
        e, k = c // n_az, c % n_az
        near = min(nearest[e, k], nearest[e, k - 1 if k > 0 else n_az - 1], nearest[e, k + 1 if k + 1 < n_az else 0])
        if near > dist[i] * (1.0 + margin_frac) + margin_m:
            use[i] = False
    return use, nearest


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
) -> Tuple[np.ndarray, np.ndarray]:
    """``sky_evidence.sky_usable_numpy`` as two loops: (N,) bool, the ``surfaces`` among the (N, >=3)
    points above the horizon line (``sky_pixels``' test) less, where ``check``, the earlier sweeps'
    returns the keyframe's (``from_keyframe``) see through (``sky_evidence.seen_through``'s rule on the
    direction bins ``el_bounds`` (n_el + 1) sines, ``az_cos``/``az_sin`` (n_az) the azimuth boundaries);
    and (n_el, n_az) float64, the keyframe's range image: the range of its nearest surface return per
    direction bin, inf where it has none. Float64 arithmetic in the twin's order, so the same decisions."""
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
def _sky_pixels(points, rows, to_ego, ground, clear, slope, mats, min_depth, width, height):
    n = rows.shape[0]
    C = mats.shape[0]
    us = np.empty((C, n), np.float32)
    vs = np.empty((C, n), np.float32)
    counts = np.zeros(C, np.int64)
    for j in range(n):
        i = rows[j]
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
    rows: Optional[np.ndarray] = None,
):
    """``sky_evidence.sky_pixels_numpy`` as one loop: [(M_c, 2) float32 pixel (u, v)] per camera of the
    (N, >=3) points above the horizon line (``ego z - ground >= clear - slope * rho``, ``to_ego`` (3, 4)),
    projected by ``mats`` (C, 3, 4) (pixel u, v times depth; depth) when at least ``min_depth`` in front
    and inside ``width`` x ``height``; float64 arithmetic in the twin's order, so the same values.
    ``rows`` (M,) int: of ``points[rows]`` only, in that order, without copying them out first."""
    us, vs, counts = _sky_pixels(
        points,
        np.arange(len(points)) if rows is None else np.ascontiguousarray(rows, dtype=np.int64),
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


@_jit
def _missed_runs(nearest, cos_el, sin_el, cos_t, sin_t, el, has_pose, t2, ground, min_el, max_range, run_bins, above):
    n_el, n_az = nearest.shape
    run = np.zeros((n_el, n_az), np.bool_)
    for k in range(n_az):
        below = -1  # the highest bin under e with a return, in this column
        for e in range(n_el):
            if e > 0 and not math.isinf(nearest[e - 1, k]):
                below = e - 1
            if not (math.isinf(nearest[e, k]) and el[e] >= min_el):
                continue
            ok = True
            for s in range(1, run_bins + 1):
                if not (math.isinf(nearest[e, (k + s) % n_az]) and math.isinf(nearest[e, (k - s) % n_az])):
                    ok = False
                    break
            if ok and has_pose:
                j = below if below > 0 else 0
                r = nearest[j, k]
                if not math.isfinite(r):
                    r = 0.0
                c = cos_el[j]
                z = t2[0] * r * c * cos_t[k] + t2[1] * r * c * sin_t[k]
                z = z + t2[2] * r * sin_el[j] + t2[3] - ground
                ok = below >= 0 and z >= above and r <= max_range
            run[e, k] = ok
    return run


def missed_runs(
    nearest: np.ndarray,
    el: np.ndarray,
    theta: np.ndarray,
    to_ego: Optional[np.ndarray],
    ground_z: float,
    min_elevation: float,
    max_range: float,
) -> np.ndarray:
    """``sky_evidence.missed_runs_numpy`` as one loop over the range image's columns (the same float64
    arithmetic in the same order, with numpy's cosines and sines of the bins' centres, so the same
    bins): about ten times faster than its whole-array steps on a 32 x 1091 HDL-32E image."""
    has_pose = to_ego is not None
    t2 = np.ascontiguousarray(to_ego[2] if has_pose else np.zeros(4), dtype=np.float64)
    return _missed_runs(
        np.ascontiguousarray(nearest, dtype=np.float64),
        np.cos(el),
        np.sin(el),
        np.cos(theta),
        np.sin(theta),
        np.ascontiguousarray(el, dtype=np.float64),
        has_pose,
        t2,
        float(ground_z),
        float(min_elevation),
        float(max_range),
        int(MISS_RUN_BINS),
        float(MISS_ABOVE_GROUND_M),
    )


@_jit
def _hit_counts(pixels, H, W, h, w, scale_u, scale_v):
    counts = np.zeros(h * w, np.int32)
    for i in range(pixels.shape[0]):
        u, v = np.float64(pixels[i, 0]), np.float64(pixels[i, 1])
        if u >= 0 and u < W and v >= 0 and v < H:  # (NaN fails every test)
            counts[min(int(v * scale_v), h - 1) * w + min(int(u * scale_u), w - 1)] += 1
    return counts.reshape(h, w)


def hit_counts(pixels: np.ndarray, H: int, W: int, h: int, w: int) -> np.ndarray:
    """``sky_regions.hit_grid_numpy`` as one loop: (h, w) int32 count of the (N, 2) pixel (u, v) of an
    H x W image per working pixel (the same float64 products, so the same cells), without its five
    temporaries of N values: some seven times faster on the 20,000 returns of a `tiny` image."""
    if pixels.ndim != 2 or pixels.shape[1] < 2:
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    return _hit_counts(pixels, float(H), float(W), int(h), int(w), w / W, h / H)


@_jit
def _noise_responses(grey, step, scale):
    H, W = grey.shape
    n = (H - 3) // step + 1 if H > 2 else 0  # len(range(1, H - 1, step))
    m = (W - 3) // step + 1 if W > 2 else 0
    out = np.empty(n * m, np.float32)
    four, two = np.float32(4.0), np.float32(2.0)
    k = 0
    for a in range(n):
        y = 1 + a * step
        for b in range(m):
            x = 1 + b * step
            c = np.float32(grey[y, x]) * scale
            up, down = np.float32(grey[y - 1, x]) * scale, np.float32(grey[y + 1, x]) * scale
            left, right = np.float32(grey[y, x - 1]) * scale, np.float32(grey[y, x + 1]) * scale
            ul, ur = np.float32(grey[y - 1, x - 1]) * scale, np.float32(grey[y - 1, x + 1]) * scale
            dl, dr = np.float32(grey[y + 1, x - 1]) * scale, np.float32(grey[y + 1, x + 1]) * scale
            out[k] = abs(four * c - two * (((up + down) + left) + right) + (((ul + ur) + dl) + dr))
            k += 1
    return out


def noise_responses(grey: np.ndarray, step: int, scale: np.float32) -> np.ndarray:
    """(n * m,) float32 |Immerkaer response| of ``sky_measures.noise_sigma`` on the (H, W) uint8 grey image
    times ``scale`` (float32), at every ``step``-th pixel of every ``step``-th row from (1, 1): the same
    float32 values in the same order of operations, so the same median, without the nine strided
    whole-image temporaries."""
    return _noise_responses(np.ascontiguousarray(grey, dtype=np.uint8), int(step), np.float32(scale))
