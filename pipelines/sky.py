"""Sky masks from one image, unsupervised (no labels, no learned weights), with what prep knows besides.

A sky pixel is one whose ray leaves the scene: blue sky, clouds, white or grey overcast, haze, an
overexposed sky. The photometric rendering loss ignores those pixels (nothing there for a Gaussian to
explain). The mask is computed offline; prep adds two pieces of geometry when it has them
(``pipelines/sky_evidence.py`` computes both):

- the **horizon** from the camera's calibration: on a road nothing below the horizon is sky (a margin
  of a few degrees allows for pitch and slopes);
- the **lidar returns** projected into the image (any of the aggregated sweeps): a pixel a return hits
  is a surface, and so is a smooth region that is densely hit where the lidar sees it (a white wall in
  the sun looks like an overexposed sky; its lower part carries lidar returns, the sky never does).

Without them (a single photo), the mask comes from the image alone. The method, at a reduced working
resolution:

1. **Day or night** is a property of the whole image: its median and bright-end luminance (global
   exposure statistics), never the darkness of one region. By day the sky is among the bright parts of
   the image, so a dark canopy or a forested hill reaching the top of the frame is not a candidate
   however smooth it is; by night it is among the dark parts.
2. **Candidates**: pixels above the horizon, not hit by the lidar, smooth (the fine-scale detail
   ``|L - blur(L)|`` below a threshold that rises with the image's noise), on the sky's side of the
   image's brightness split (Otsu on the luminance above the horizon, with an absolute floor), and not
   foliage-coloured. Clouds, haze and overcast pass: none of the tests asks for blue.
3. **Seeds**: connected regions of candidates that touch the top border, cover a small share of the
   image at least, end above the bottom band, are not cracked into cells (a facade's texture is), are
   not densely hit by the lidar, and are brighter (by night: darker) than the rest of the image.
4. **Growth**: every pixel gets two reference colours, the local sky colour (a normalised Gaussian
   average of the current sky pixels' Lab colours) and the local colour of what is surely not sky
   (textured, below the horizon, hit, or on the far side of the brightness split). A smooth pixel that
   lies within ``sky_tolerance`` of its sky reference, nearer to it than to the other, and connected to
   the seeds joins the sky; twice. Local references follow a sky across clouds, haze and the gradient
   from horizon to zenith, where one global colour model does not. Small enclosed holes that are not
   textured (a cloud's core, the sun's glare) become sky.
5. **Full resolution**: the mask is resized and, in a band a few working pixels wide around its
   boundary, re-decided pixel by pixel by the same two references, so a canopy's edge lands on the
   pixel; lidar hits and the horizon are applied at full resolution too.

The mask excludes sky from a loss, so a wall called sky costs supervision while a missed sky pixel
costs little: the thresholds err towards "not sky", and an image with no qualifying region gets an
all-False mask. ``benchmarks/bench_sky.py`` measures it on the synthetic world and on hand-labelled
real frames.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np

from tacocc.errors import DataError


@dataclass(frozen=True)
class SkyMaskConfig:
    """Thresholds of :func:`sky_mask`. Colour distances are CIE Lab units (L in 0..100); lengths are
    working pixels unless a name says otherwise."""

    work_width: int = 160  # working resolution across (height keeps the aspect ratio); never upscales
    blur_sigma: float = 1.0  # Gaussian denoising before the edge test
    edge_threshold: float = 4.5  # colour gradient (Lab units per working pixel) at and above which a pixel is an edge
    texture_threshold: float = 1.4  # median |L - blur(L)| at and above which a pixel is textured ...
    texture_noise_gain: float = 0.5  # ... plus this times the image's noise at the working resolution ...
    texture_noise_cap: float = 1.0  # ... taken at most this large
    seed_texture: float = 0.22  # a seed region's median detail is below this plus the same noise term
    night_median_l: float = 45.0  # an image whose median L reaches this is a day image, ...
    night_bright_l: float = 60.0  # ... as is one whose 95th percentile reaches this with a median of dark_median_l;
    day_bright_l: float = 70.0  # ... and any whose 95th percentile reaches this;
    dark_median_l: float = 30.0  # one whose median L is below this ...
    dark_bright_l: float = 48.0  # ... and whose 95th percentile L is below this a night image; others are dim
    day_min_l: float = 25.0  # by day a sky pixel is at least this bright ...
    day_split_scale: float = 0.9  # ... and at least this share of the image's brightness split (Otsu)
    night_max_l: float = 40.0  # by night a sky pixel is at most this bright
    foliage_chroma: float = 12.0  # a pixel whose hue is green (a* < 0 < b*) with this chroma is foliage
    min_seed_frac: float = 0.004  # the main seed region covers at least this share of the image ...
    min_part_frac: float = 0.1  # ... and another that joins it at least this share of that
    max_crack_frac: float = 0.02  # a main seed region's share of one-pixel cracks is at most this ...
    max_part_crack_frac: float = 0.15  # ... a region that joins it this ...
    part_texture_scale: float = 1.5  # ... and its median detail at most this times the main seed's limit
    max_sky_frac: float = 0.85  # a region covering more than this is a wall in front of the camera
    brightness_margin: float = 3.0  # day seed mean L minus the median L of the rest, at least
    lidar_gap_px: int = 5  # gaps between lidar hits up to this many working rows (3 columns) are surface too
    min_surface_px: int = 3  # hits (gaps closed) covering fewer pixels than this are no surface to continue
    lidar_region_frac: float = 0.5  # a smooth region this much of which the lidar shows to be a surface is one
    surface_tolerance: float = 5.0  # a lidar surface continues upwards through pixels this close to its colour
    reference_sigma: float = 6.0  # Gaussian sigma of the local reference colours
    reference_fade: float = 0.05  # the sky's local departures from its field fade where its weight is below this
    max_fit_pixels: int = 1500  # pixels a field fit uses at most (a fixed-stride subsample)
    blue_b: float = -8.0  # a seed whose mean b* is below this is blue
    cloud_chroma: float = 8.0  # a region beside a blue main seed, brighter and of lower chroma than this, ...
    cloud_reach: int = 4  # ... within this many pixels of the seed, is a cloud
    seed_consistency: float = 14.0  # a seed region apart from the main one must lie this close to its field
    sky_tolerance: float = 15  # Lab distance to the local sky colour below which a pixel may be sky ...
    reference_ratio: float = 1.0  # ... and at most this times its distance to the not-sky colour
    grow_rounds: int = 1  # rounds of recomputing the references and growing the mask
    bottom_frac: float = 0.25  # no seed reaches into the bottom band of the image
    low_frac: float = 1.0 / 3.0  # without a horizon, sky in the bottom third must match its reference ...
    low_tolerance_scale: float = 0.5  # ... within this share of sky_tolerance
    open_px: int = 1  # radius of the morphological opening that removes specks
    hole_area_frac: float = 0.1  # a region the sky surrounds (a cloud) covers at most this share of the image ...
    surround_frac: float = 0.6  # ... and the sky at least this share of its boundary
    refine_band: int = 6  # half-width of the boundary band re-decided at full resolution


def _check_image(image_rgb: np.ndarray, source: Optional[str]) -> None:
    if not isinstance(image_rgb, np.ndarray):
        raise DataError(source, f"image_rgb: expected a numpy array, got {type(image_rgb).__name__}")
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise DataError(source, f"image_rgb: expected shape (H, W, 3), got {image_rgb.shape}")
    if image_rgb.dtype != np.uint8:
        raise DataError(source, f"image_rgb: expected dtype uint8, got {image_rgb.dtype}")
    if image_rgb.shape[0] < 8 or image_rgb.shape[1] < 8:
        raise DataError(source, f"image_rgb: {image_rgb.shape[1]}x{image_rgb.shape[0]} is too small (8x8 at least)")


def _check_evidence(horizon_rows: Optional[np.ndarray], lidar_pixels: Optional[np.ndarray], width: int,
                    source: Optional[str]) -> None:
    if horizon_rows is not None:
        h = np.asarray(horizon_rows)
        if h.shape != (width,) or not np.issubdtype(h.dtype, np.number):
            raise DataError(source, f"horizon_rows: expected ({width},) numbers (one row per image column), got "
                                    f"shape {h.shape}")
    if lidar_pixels is not None:
        p = np.asarray(lidar_pixels)
        if p.ndim != 2 or p.shape[1] != 2 or not np.issubdtype(p.dtype, np.number):
            raise DataError(source, f"lidar_pixels: expected (N, 2) pixel coordinates (u, v), got shape {p.shape}")


def _sum3(x: np.ndarray) -> np.ndarray:
    """``x.sum(-1)`` of an (..., 3) array, summed in the order numpy's reduction takes, so bit for bit
    the same (tested), without the reduction's per-pixel overhead."""
    return x[..., 0] + x[..., 1] + x[..., 2]


def _norm3(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` of an (..., 3) array, bit for bit (tested)."""
    return np.sqrt(_sum3(x * x))


def _lab(rgb_u8: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb_u8.astype(np.float32) * np.float32(1.0 / 255.0), cv2.COLOR_RGB2Lab)


def _noise_sigma(L: np.ndarray, step: int = 2) -> float:
    """Per-pixel noise of an L image (Immerkaer's mask, median absolute response: robust to texture
    and edges while they cover under half the image), the mask evaluated at every ``step``-th pixel of
    every ``step``-th row (a median of many thousand responses needs no more)."""
    h, w = L.shape
    if h < 3 or w < 3:
        return 0.0
    c = L[1:h - 1:step, 1:w - 1:step]
    n, m = c.shape

    def at(dy, dx):
        return L[1 + dy: 1 + dy + step * (n - 1) + 1: step, 1 + dx: 1 + dx + step * (m - 1) + 1: step]

    response = 4 * c - 2 * (at(-1, 0) + at(1, 0) + at(0, -1) + at(0, 1)) + (at(-1, -1) + at(-1, 1) + at(1, -1) + at(1, 1))
    return float(np.median(np.abs(response))) / (6.0 * 0.6745)


def _gradient(lab: np.ndarray) -> np.ndarray:
    """(h, w) colour gradient magnitude, Lab units per pixel."""
    gx = cv2.Sobel(lab, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(lab, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt(_sum3(gx * gx + gy * gy)) * np.float32(0.125)


def _texture(L: np.ndarray) -> np.ndarray:
    """(h, w) fine-scale detail |L - blur(L)|, median-filtered: one edge line (a pole, a roof) is no
    texture, a pattern is. The border is padded by point reflection (2 L0 - L1, ...), which continues
    a ramp: a mirror would fold the sky's gradient from horizon to zenith into detail along the top."""
    p = 3
    pad = cv2.copyMakeBorder(L, p, p, p, p, cv2.BORDER_REFLECT_101)
    pad[:p] = 2 * pad[p] - pad[:p]
    pad[-p:] = 2 * pad[-p - 1] - pad[-p:]
    pad[:, :p] = 2 * pad[:, p:p + 1] - pad[:, :p]
    pad[:, -p:] = 2 * pad[:, -p - 1:-p] - pad[:, -p:]
    detail = np.abs(L - cv2.GaussianBlur(pad, (0, 0), 1.0)[p:-p, p:-p])
    return cv2.medianBlur(detail, 3)


def working_luminance(image_rgb: np.ndarray, cfg: SkyMaskConfig = SkyMaskConfig()) -> np.ndarray:
    """(h, w) float32 L of the image at the working resolution (what ``exposure`` looks at)."""
    H, W = image_rgb.shape[:2]
    w = min(cfg.work_width, W)
    h = max(8, int(round(H * w / W)))
    small = cv2.resize(np.ascontiguousarray(image_rgb), (w, h), interpolation=cv2.INTER_AREA) if (w, h) != (W, H) else image_rgb
    return _lab(small)[..., 0]


def keyframe_exposure(images_rgb, cfg: SkyMaskConfig = SkyMaskConfig()) -> str:
    """``exposure`` of the cameras of one moment taken together: day or night holds for all six, and a
    wall lit by the headlights in one of them does not make the night a day."""
    return exposure(np.concatenate([working_luminance(im, cfg).ravel() for im in images_rgb]), cfg)


def exposure(L: np.ndarray, cfg: SkyMaskConfig = SkyMaskConfig()) -> str:
    """"day", "night" or "dim", from an image's L channel (any size): a property of the whole image
    (its median and its bright end), never of one dark region such as a canopy. A dim image (dusk,
    overcast, an unlit side street) is looked at by day first."""
    median, bright = np.percentile(L, [50.0, 95.0])
    if (median >= cfg.night_median_l or (median >= cfg.dark_median_l and bright >= cfg.night_bright_l)
            or bright >= cfg.day_bright_l):
        return "day"
    if median < cfg.dark_median_l and bright < cfg.dark_bright_l:
        return "night"
    return "dim"


def _otsu(values: np.ndarray) -> float:
    """Otsu's threshold of values in 0..100 (256 bins)."""
    if values.size == 0:
        return 50.0
    hist = np.bincount(np.clip((values * 2.55).astype(np.int64), 0, 255), minlength=256).astype(np.float64)
    centres = (np.arange(256) + 0.5) / 2.55
    w0 = np.cumsum(hist)
    m0 = np.cumsum(hist * centres)
    total, mean = w0[-1], m0[-1]
    w1 = total - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mean * w0 - total * m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1
    return float(centres[int(np.argmax(between))])


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian blur of ``sigma`` (>= 2) working pixels, taken at half the resolution and resized
    back: the references it feeds vary on the scale of sigma, and this costs an eighth."""
    h, w = x.shape[:2]
    if min(h, w) < 8:
        return cv2.GaussianBlur(x, (0, 0), sigma)
    half = cv2.resize(x, ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_AREA)
    return cv2.resize(cv2.GaussianBlur(half, (0, 0), sigma / 2), (w, h), interpolation=cv2.INTER_LINEAR)


def _normalised_blur(lab: np.ndarray, weight: np.ndarray, sigma: float) -> Tuple[np.ndarray, np.ndarray]:
    """Gaussian-weighted mean colour of the pixels in ``weight`` around every pixel, and the weight
    there (0 where no such pixel is near)."""
    wf = weight.astype(np.float32)
    both = _smooth(np.concatenate([lab * wf[..., None], wf[..., None]], axis=2), sigma)
    w = both[..., 3]
    return both[..., :3] / np.maximum(w, 1e-6)[..., None], w


def _design(h: int, w: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N, 6) quadratic monomials of normalised coordinates (x, y in [-1, 1] across the working image).
    A sky changes with elevation, whose lines of equal value bend in a pinhole image (hence x^2, xy)."""
    x = cols * np.float32(2.0 / max(w - 1, 1)) - 1.0
    y = rows * np.float32(2.0 / max(h - 1, 1)) - 1.0
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], -1)


def _sky_field(lab: np.ndarray, region: np.ndarray, cfg: "SkyMaskConfig") -> np.ndarray:
    """(h, w, 3) a quadratic colour field per Lab channel fitted to ``region`` (robust: refitted on its
    inliers), evaluated everywhere: the sky's slow change from horizon to zenith."""
    h, w = region.shape
    pixels = np.flatnonzero(region)
    pixels = pixels[:: max(1, pixels.size // cfg.max_fit_pixels)]
    rows, cols = np.divmod(pixels, w)
    A = _design(h, w, rows.astype(np.float32), cols.astype(np.float32)).astype(np.float64)
    b = lab.reshape(h * w, 3)[pixels].astype(np.float64)

    def solve(A_, b_):  # normal equations with a tiny ridge: a one-row region stays solvable
        AtA = A_.T @ A_
        AtA[np.diag_indices_from(AtA)] += 1e-6 * max(len(A_), 1)
        return np.linalg.solve(AtA, A_.T @ b_)

    coef = solve(A, b)
    for _ in range(2):
        keep = _norm3(A @ coef - b) < cfg.sky_tolerance
        if keep.sum() < 4 * A.shape[1]:
            break
        coef = solve(A[keep], b[keep])
    return (_grid_design(h, w) @ coef.astype(np.float32)).reshape(h, w, 3)


@functools.lru_cache(maxsize=8)
def _grid_design(h: int, w: int) -> np.ndarray:
    """(h * w, 6) float32 ``_design`` of every working pixel, row-major; read-only, shared by every
    image of this working size (a keyframe's six cameras share one)."""
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    design = _design(h, w, rows.ravel(), cols.ravel())
    design.flags.writeable = False
    return design


def _sky_reference(lab: np.ndarray, sky: np.ndarray, cfg: SkyMaskConfig) -> np.ndarray:
    """(h, w, 3) the local sky colour: the sky's quadratic field plus the local mean of the sky pixels'
    departures from it (clouds, haze), fading away from them."""
    field = _sky_field(lab, sky, cfg)
    weight = sky.astype(np.float32)
    both = _smooth(np.concatenate([(lab - field) * weight[..., None], weight[..., None]], axis=2), cfg.reference_sigma)
    return field + both[..., :3] / (both[..., 3] + np.float32(cfg.reference_fade))[..., None]


def _references(lab: np.ndarray, sky: np.ndarray, other: np.ndarray, cfg: SkyMaskConfig):
    """(h, w, 3) local sky and not-sky reference colours (``_sky_reference``; the local mean colour of
    the not-sky pixels, their global mean where none is near)."""
    sky_ref = _sky_reference(lab, sky, cfg)
    other_ref, w = _normalised_blur(lab, other, cfg.reference_sigma)
    far = w < 1e-3
    if far.any():
        other_ref[far] = lab[other].mean(axis=0) if other.any() else np.float32(1e6)
    return sky_ref, other_ref


def _hit_grid(lidar_pixels: Optional[np.ndarray], H: int, W: int, h: int, w: int) -> Optional[np.ndarray]:
    """(h, w) int32 count of lidar hits per working pixel, or None."""
    if lidar_pixels is None:
        return None
    p = np.asarray(lidar_pixels, dtype=np.float64)
    u, v = p[:, 0], p[:, 1]
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    cu = np.minimum((u[ok] * (w / W)).astype(np.int64), w - 1)
    cv = np.minimum((v[ok] * (h / H)).astype(np.int64), h - 1)
    return np.bincount(cv * w + cu, minlength=h * w).reshape(h, w).astype(np.int32)


def _lidar_surface(hits: np.ndarray, cfg: SkyMaskConfig) -> np.ndarray:
    """(h, w) bool: the pixels the lidar shows to be a surface. A return hits a pixel; the rings of a
    spinning lidar cross a surface in lines a few rows apart, and the rows between two hit lines are
    the same surface, so gaps up to ``lidar_gap_px`` rows (and a column) are closed. Above the top-most
    hit nothing is closed: a sky above a wall stays a candidate, while the wall between its rings does not."""
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (3, cfg.lidar_gap_px))
    hit = (hits > 0).astype(np.uint8)
    return (cv2.morphologyEx(hit, cv2.MORPH_CLOSE, k, borderType=cv2.BORDER_CONSTANT, borderValue=0) | hit) > 0


def _surface_above(lab: np.ndarray, surface: np.ndarray, edge: np.ndarray, cfg: SkyMaskConfig) -> np.ndarray:
    """(h, w) bool: the pixels above the lidar's top-most surface pixel of each column that continue
    that surface: an unbroken run upwards with no edge and a colour within ``surface_tolerance`` of
    the surface's top (a wall rises above the lidar's top ring; its roofline or a change of colour
    ends it)."""
    h, w = surface.shape
    has = surface.any(axis=0)
    top = np.where(has, surface.argmax(axis=0), h)
    cols = np.arange(w)
    ref = lab[np.minimum(top, h - 1), cols]
    rows = np.arange(h)[:, None]
    above = (rows < top[None, :]) & has[None, :]
    same = ~edge & (_norm3(lab - ref[None, :, :]) < cfg.surface_tolerance)
    run = np.cumprod((same | ~above)[::-1], axis=0)[::-1].astype(bool)
    return run & above


def _components(mask: np.ndarray, edge: np.ndarray):
    """Components of ``mask`` with its one-pixel cracks closed, but never across an edge."""
    s8 = mask.astype(np.uint8)
    joined = (cv2.morphologyEx(s8, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) & ~edge) | s8
    n, lbl, stats, _ = cv2.connectedComponentsWithStats(joined, connectivity=4)
    return joined, n, lbl, stats


def _seeds(lab: np.ndarray, candidate: np.ndarray, strict: np.ndarray, edge: np.ndarray, texture: np.ndarray,
           noise: float, night: bool, cfg: SkyMaskConfig, luminance: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """The candidate pixels of the regions that pass the size, crack, texture and brightness tests and
    belong to one sky (below). A region is a component of the candidates with one-pixel cracks closed
    (never across an edge): a textured wall breaks into flat cells with faint seams, which closing
    joins into one cracked region."""
    h, w = candidate.shape
    full_h = luminance.shape[0]  # the whole working image, of which these rows may be the top part
    area_all = full_h * w
    L = lab[..., 0]
    joined, n, lbl, stats = _components(candidate, edge.astype(np.uint8))
    top = set(np.unique(lbl[0][joined[0] > 0]).tolist())
    hist = _histogram(luminance)
    seed = np.zeros((h, w), bool)
    passed, at_top, sizes = [], [], []
    for t in range(1, n):
        area = stats[t, cv2.CC_STAT_AREA]
        # small regions may join a main seed (a sky split by poles and branches), never be one
        if t == 0 or area < cfg.min_part_frac * cfg.min_seed_frac * area_all or area > cfg.max_sky_frac * area_all:
            continue
        if stats[t, cv2.CC_STAT_TOP] + stats[t, cv2.CC_STAT_HEIGHT] > full_h * (1.0 - cfg.bottom_frac):
            continue  # smooth from the top border into the bottom band: a wall in front of the camera
        region = lbl == t
        flat = region & candidate
        crack = 1.0 - (flat.sum() + (region & hit).sum()) / area  # a lidar hit is no crack of a texture
        detail = float(np.median(texture[flat]))
        limit = cfg.seed_texture + cfg.texture_noise_gain * noise
        # a main seed must be smooth throughout; a part that joins it (a pocket of sky between trees,
        # crossed by twigs) may be less so, for it must also have the main one's colour
        # it touches the top border, or, where the lidar says what is a surface, it is blue (the sky
        # seen below a canopy that fills the top of the frame)
        high = t in top or (hit.any() and not night and float(np.median(lab[..., 2][flat])) < cfg.blue_b)
        main_ok = high and crack <= cfg.max_crack_frac and detail < limit
        if not main_ok and (crack > cfg.max_part_crack_frac or detail >= cfg.part_texture_scale * limit):
            continue
        mean_l = float(L[flat].mean())
        gap = mean_l - _median_without(hist, L[region])  # against the rest of the whole image
        if night or gap >= cfg.brightness_margin:  # by day the sky is brighter than the rest
            passed.append(region & strict if main_ok and (region & strict).any() else flat)
            at_top.append(main_ok)
            sizes.append(int(flat.sum()))
    if not any(at_top):
        return seed
    # One sky: the main seed touches the top border and is the largest and smoothest such region (a blue
    # one counts double: no other large smooth region of a street scene is blue); another region, at the
    # top or below it (the sky between clouds, or split by a tree or a pole), joins only if its colour
    # lies on the main one's field or among its colours. A sunlit white wall beside a blue sky is a
    # region of its own, far off that field; the parts of a sky split by a tree lie on it.
    score = [f.sum() * (2.0 if lab[f][:, 2].mean() < cfg.blue_b else 1.0)
             / (float(np.median(texture[f])) + cfg.texture_noise_gain * noise + 0.05) * (1.0 if up else 0.0)
             for f, up in zip(passed, at_top)]
    best = int(np.argmax(score))
    main = passed[best]
    if sizes[best] < cfg.min_seed_frac * area_all:
        return seed
    seed |= main
    if len(passed) > 1:
        field = _sky_field(lab, main, cfg)
        palette = lab[main][:: max(1, int(main.sum()) // 256)]  # the main seed's colours
        main_l = float(np.median(lab[main][:, 0]))
        main_blue = float(np.median(lab[main][:, 2])) < cfg.blue_b
        reach = np.ones((2 * cfg.cloud_reach + 1,) * 2, np.uint8)
        left = [f for f in passed if f is not main]
        for _ in range(3):  # a cloud may touch a part that joined before it
            near = cv2.dilate(seed.astype(np.uint8), reach) > 0
            rest = []
            for f in left:
                on_field = np.median(_norm3(lab[f] - field[f])) < cfg.seed_consistency
                colour = np.median(lab[f], axis=0)
                in_palette = _norm3(palette - colour).min() < cfg.seed_consistency
                blue = not night and colour[2] < cfg.blue_b  # blue between white clouds: sky all the same
                # a white or grey cloud beside a blue sky (across the edge between them), brighter than it
                cloud = (not night and main_blue and np.hypot(colour[1], colour[2]) < cfg.cloud_chroma
                         and colour[0] >= main_l and (f & near).any())
                if on_field or in_palette or blue or cloud:
                    seed |= f
                else:
                    rest.append(f)
            if len(rest) == len(left):
                break
            left = rest
    return seed


def _histogram(L: np.ndarray) -> np.ndarray:
    """(512,) counts of L in bins of 100 / 512."""
    return np.bincount(np.clip((L.ravel() * 5.12).astype(np.int64), 0, 511), minlength=512)


def _median_without(hist: np.ndarray, values: np.ndarray) -> float:
    """The median (to a bin of 0.2) of the values ``hist`` counts, less ``values`` (a part of them)."""
    rest = hist - _histogram(values)
    cum = np.cumsum(rest)
    if cum[-1] <= 0:
        return 0.0
    return (int(np.searchsorted(cum, (cum[-1] + 1) / 2.0)) + 0.5) / 5.12


def _fill_holes(sky: np.ndarray, fillable: np.ndarray, cfg: SkyMaskConfig, area_all: int) -> np.ndarray:
    """The mask, opened (specks go), with the regions of ``fillable`` pixels (untextured, above the
    horizon, not hit; by day as bright as the sky's darker part) that the sky surrounds: a region
    joins when at least ``surround_frac`` of its boundary inside the image is sky and it covers under
    ``hole_area_frac`` of the image. Clouds, the sun's glare and haze patches are such regions; a wall
    below the sky is not (its boundary runs along the ground and its neighbours)."""
    h, w = sky.shape
    m = sky.astype(np.uint8)
    if cfg.open_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.open_px + 1,) * 2)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    sky = m.astype(bool)
    n, lbl, stats, _ = cv2.connectedComponentsWithStats((fillable & ~sky).astype(np.uint8), connectivity=4)
    if n <= 1:
        return sky
    touching, total = np.zeros(n), np.zeros(n)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):  # 4-neighbours across the region's boundary
        a = lbl[max(0, -dy): h - max(0, dy), max(0, -dx): w - max(0, dx)]
        b = lbl[max(0, dy): h - max(0, -dy), max(0, dx): w - max(0, -dx)]
        nb_sky = sky[max(0, dy): h - max(0, -dy), max(0, dx): w - max(0, -dx)]
        edge = (a > 0) & (b != a)
        total += np.bincount(a[edge], minlength=n)
        touching += np.bincount(a[edge], weights=nb_sky[edge], minlength=n)
    ok = (touching >= cfg.surround_frac * np.maximum(total, 1)) & (total > 0)
    ok &= stats[:, cv2.CC_STAT_AREA] < cfg.hole_area_frac * area_all
    ok[0] = False
    return sky | ok[lbl]


def _tolerance(h: int, w: int, has_horizon: bool, cfg: SkyMaskConfig) -> np.ndarray:
    """(h, 1) the sky tolerance per row: tighter in the bottom third when no horizon says where the
    ground begins (a distant road at night, a pale wall at dusk come close to the sky's colour)."""
    tol = np.full((h, 1), cfg.sky_tolerance, np.float32)
    if not has_horizon:
        tol[int(round(h * (1.0 - cfg.low_frac))):] *= cfg.low_tolerance_scale
    return tol


@dataclass
class _Frame:
    """What both passes share: the working image and its measurements."""

    raw: np.ndarray  # (h, w, 3) Lab
    noise: float  # the sensor's noise at the working resolution, L units
    texture: np.ndarray  # (h, w) fine-scale detail
    textured: np.ndarray  # (h, w) bool
    below: np.ndarray  # (h, w) bool: below the horizon
    hit: np.ndarray  # (h, w) bool: a surface by the lidar
    has_horizon: bool
    full_h: int  # the working image's rows; h is fewer where the horizon crops the rows below it off
    luminance: np.ndarray  # (full_h, w) L of the whole working image (for the exposure)


def _frame(image_rgb: np.ndarray, horizon_rows: Optional[np.ndarray], lidar_pixels: Optional[np.ndarray],
           cfg: SkyMaskConfig) -> _Frame:
    H, W = image_rgb.shape[:2]
    w = min(cfg.work_width, W)
    h = max(8, int(round(H * w / W)))
    small = cv2.resize(image_rgb, (w, h), interpolation=cv2.INTER_AREA) if (w, h) != (W, H) else image_rgb
    raw = _lab(small)
    # the sensor's noise, measured at full resolution (at the working one texture swamps it), as it is
    # left after area averaging by W / w
    gray = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) * np.float32(100.0 / 255.0)
    step = max(2, int(np.sqrt(H * W / 40000.0)))  # about 10,000 responses whatever the size
    noise = min(_noise_sigma(gray, step) * (w / W), cfg.texture_noise_cap)
    texture = _texture(raw[..., 0])
    textured = texture >= cfg.texture_threshold + cfg.texture_noise_gain * noise
    if horizon_rows is not None:  # the horizon at each working column, in working rows
        cols = np.minimum(((np.arange(w) + 0.5) * (W / w)).astype(np.int64), W - 1)
        rows = np.arange(h, dtype=np.float64)[:, None]
        below = rows > (np.asarray(horizon_rows, np.float64)[cols][None, :] + 0.5) * (h / H) - 0.5
    else:
        below = np.zeros((h, w), bool)
    hits = _hit_grid(lidar_pixels, H, W, h, w)
    hit = _lidar_surface(hits, cfg) if hits is not None else np.zeros((h, w), bool)
    luminance = raw[..., 0]
    # below the horizon nothing is sky: the passes look at the rows above it only (a few more, in steps
    # of 4 rows, so that the images of a rig share few working sizes)
    open_rows = np.flatnonzero(~below.all(axis=1))
    keep = min(h, max(8, -(-(int(open_rows[-1]) + 4 if len(open_rows) else 0) // 4) * 4))
    if keep < h:
        raw, texture, textured, below, hit = (a[:keep] for a in (raw, texture, textured, below, hit))
    return _Frame(raw, noise, texture, textured, below, hit, horizon_rows is not None, h, luminance)


def _pass(f: _Frame, night: bool, cfg: SkyMaskConfig) -> dict:
    """One pass at the working resolution, for a bright sky by day or a dark one by night: the stages
    by name; ``sky`` is all False when no region qualifies."""
    raw, texture, textured, below, hit, noise = f.raw, f.texture, f.textured, f.below, f.hit, f.noise
    h, w = raw.shape[:2]
    image_area = f.full_h * w  # shares of the image are of the whole working image
    L = raw[..., 0]
    lab = cv2.GaussianBlur(raw, (0, 0), cfg.blur_sigma * (1.5 if night else 1.0))
    above = ~below
    if night:
        # a night image is noise at the pixel level: texture, edges and the noise itself are measured on
        # the denoised copy. The sky is not the darkest thing at night (clouds glow with the city's
        # light, unlit trees and walls are darker): it is on the unlit side of the split.
        texture = _texture(lab[..., 0])
        noise = _noise_sigma(lab[..., 0])
        textured = texture >= cfg.texture_threshold + cfg.texture_noise_gain * noise
        split = _otsu(L[above]) if above.any() else cfg.night_max_l
        tone = L <= max(cfg.night_max_l, split)
        edge = _gradient(lab) >= cfg.edge_threshold * 0.75
        smooth = ~textured & ~edge
        foliage = np.zeros((h, w), bool)
    else:
        split = _otsu(L[above]) if above.any() else 50.0
        tone = L >= max(cfg.day_min_l, cfg.day_split_scale * split)
        a, b = raw[..., 1], raw[..., 2]
        foliage = (a < 0) & (b > 0) & (np.hypot(a, b) >= cfg.foliage_chroma)
        tone &= ~foliage
        # the gradient of the unblurred image: a blur spreads a wall's edge against the sky into a ramp
        # as gentle as the sky's own change from horizon to zenith
        edge = _gradient(raw) >= cfg.edge_threshold
        smooth = ~textured & ~edge
    candidate = tone & smooth & above
    if hit.any():
        # a surface continues upwards and through its smooth region from hits of a few pixels at least:
        # a lone return (a speck of dust, a stray far echo) hides its own pixel only
        n, lbl, stats, _ = cv2.connectedComponentsWithStats(hit.astype(np.uint8), connectivity=8)
        solid = (stats[:, cv2.CC_STAT_AREA] >= cfg.min_surface_px)[lbl] & hit
        hit = hit | _surface_above(lab, solid, edge, cfg)
        # a smooth region that runs into the lidar's surface without an edge is that surface, also
        # above the lidar's top ring (a wall seen higher than the lidar reaches)
        _, n, lbl, _ = _components(candidate, edge.astype(np.uint8))
        area = np.bincount(lbl.ravel(), minlength=n)
        seen = np.bincount(lbl[solid], minlength=n)
        surface = seen >= cfg.lidar_region_frac * np.maximum(area, 1)
        surface[0] = False
        hit = hit | (surface[lbl] & candidate)
    candidate &= ~hit
    # the main seed is smoother still: a surface's texture, faint at this resolution, shows in a window
    strict = candidate & (cv2.medianBlur(texture, 5) < cfg.seed_texture + cfg.texture_noise_gain * noise)
    out = dict(sky=np.zeros((h, w), bool), night=night, noise=noise, split=split, below=below, hit=hit,
               candidate=candidate, sky_ref=None, other_ref=None, size=(w, f.full_h))
    seed = _seeds(lab, candidate, strict, edge, texture, noise, night, cfg, f.luminance, hit)
    if night and seed.any():
        # a dark wall in the dark merges with the sky where no edge parts them; its colour does not
        # lie on the sky's field (fitted robustly, so on the sky, the larger part)
        pure = (_norm3(lab - _sky_field(lab, seed, cfg)) < cfg.sky_tolerance) & seed
        n, lbl = cv2.connectedComponents(pure.astype(np.uint8), connectivity=4)
        top = np.unique(lbl[0][pure[0]])
        seed = np.isin(lbl, top[top > 0])
    out["seed"] = seed
    if not seed.any():
        return out
    # surely not sky: textured (by day), below the horizon, hit, or well on the far side of the split
    if night:
        far_side = L > max(cfg.night_max_l, split) * 1.5
    else:
        far_side = (L < 0.7 * max(cfg.day_min_l, cfg.day_split_scale * split)) | textured | foliage
    other = below | hit | far_side
    sky = seed
    loose = ~textured
    tolerance = _tolerance(h, w, f.has_horizon, cfg)
    for _ in range(cfg.grow_rounds):
        sky_ref, other_ref = _references(lab, sky, other & ~sky, cfg)
        d_sky = _norm3(lab - sky_ref)
        d_other = _norm3(lab - other_ref)
        inside = (loose & ~edge & above & ~hit & (d_sky < tolerance)
                  & (d_sky <= cfg.reference_ratio * d_other))
        if not night:  # smooth blue on the sky's side of the split is sky too, however white the sky grown so far
            inside |= tone & smooth & above & ~hit & (lab[..., 2] < cfg.blue_b)
        inside = inside.astype(np.uint8)
        _, lbl = cv2.connectedComponents(inside, connectivity=4)
        keep = np.unique(lbl[seed & (inside > 0)])
        sky = np.isin(lbl, keep[keep > 0]) | seed
    fillable = above & ~hit & ~textured
    if not night:  # by day a hole must be on the sky's side of the brightness split (blue between clouds is)
        fillable &= L >= min(float(np.percentile(L[sky], 10)), max(cfg.day_min_l, cfg.day_split_scale * split))
    sky = _fill_holes(sky, fillable, cfg, image_area)
    if sky.any() and sky.sum() <= cfg.max_sky_frac * image_area:
        # the grown sky's own colours for the band at full resolution; the other side has hardly changed
        sky_ref = _sky_reference(lab, sky, cfg)
        if h < f.full_h:  # back to the whole working image: nothing below the rows looked at is sky
            rest = f.full_h - h
            sky = np.pad(sky, ((0, rest), (0, 0)))
            sky_ref, other_ref = (np.pad(r, ((0, rest), (0, 0), (0, 0)), mode="edge") for r in (sky_ref, other_ref))
        out.update(sky=sky, sky_ref=sky_ref, other_ref=other_ref)
    return out


def _working_mask(image_rgb: np.ndarray, horizon_rows: Optional[np.ndarray], lidar_pixels: Optional[np.ndarray],
                  cfg: SkyMaskConfig, kind: Optional[str] = None, f: Optional[_Frame] = None) -> dict:
    """The stages of the pass the exposure calls for (a dim image: by day if that finds a sky)."""
    f = f or _frame(image_rgb, horizon_rows, lidar_pixels, cfg)
    kind = kind or exposure(f.luminance, cfg)
    if kind != "dim":
        return _pass(f, kind == "night", cfg)
    out = _pass(f, False, cfg)
    return out if out["sky"].any() else _pass(f, True, cfg)


def _bilinear(image: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(h, w, 3) float32 image sampled at (N,) fractional rows and columns (edges replicated) -> (N, 3):
    OpenCV's remap, with the N samples laid out as rows of 1024 (remap's maps are at most 32767 long)."""
    n = len(r)
    cols = 1024
    rows = max(1, -(-n // cols))
    map_x = np.zeros(rows * cols, np.float32)
    map_y = np.zeros(rows * cols, np.float32)
    map_x[:n], map_y[:n] = c, r
    out = cv2.remap(image, map_x.reshape(rows, cols), map_y.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n]


def _upsample(stages: dict, image_rgb: np.ndarray, horizon_rows: Optional[np.ndarray],
              lidar_pixels: Optional[np.ndarray], cfg: SkyMaskConfig) -> np.ndarray:
    """The working mask at full resolution, its boundary band re-decided pixel by pixel by the local
    references (at night on a box-filtered copy: one noisy pixel says little). Only the band's pixels
    are converted to Lab, so the cost grows with the length of the boundary, not with the image."""
    H, W = image_rgb.shape[:2]
    sky = stages["sky"]
    w, h = stages["size"]
    up = cv2.resize(sky.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0  # the band re-decides edges
    if cfg.refine_band > 0 and (w, h) != (W, H):
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.refine_band + 1,) * 2)
        s8 = sky.astype(np.uint8)
        band = cv2.resize(cv2.dilate(s8, k) - cv2.erode(s8, k), (W, H), interpolation=cv2.INTER_NEAREST)
        flat = np.flatnonzero(band)
        if flat.size:
            rows, cols = np.divmod(flat, W)
            source = image_rgb
            if stages["night"]:
                size = 2 * int(round(1.5 * cfg.blur_sigma * W / w)) + 1
                source = cv2.blur(image_rgb, (size, size))
            lab = _lab(np.take(source.reshape(H * W, 3), flat, axis=0)[:, None, :])[:, 0, :]
            # full-resolution pixel centres in working-pixel coordinates, where the references live
            r = ((rows + 0.5) * (h / H) - 0.5).astype(np.float32)
            c = ((cols + 0.5) * (w / W) - 0.5).astype(np.float32)
            refs = [_bilinear(ref, r, c) for ref in (stages["sky_ref"], stages["other_ref"])]
            d_sky, d_other = _norm3(lab - refs[0]), _norm3(lab - refs[1])
            tolerance = _tolerance(H, W, horizon_rows is not None, cfg)[rows, 0]
            test = (d_sky < tolerance) & (d_sky <= cfg.reference_ratio * d_other)
            core = up.copy()  # the working mask where the band's test agrees: what a band pixel must reach
            core.reshape(H * W)[flat] &= test
            up.reshape(H * W)[flat] = test
            _, lbl = cv2.connectedComponents(up.astype(np.uint8), connectivity=8)
            keep = np.unique(lbl[core])
            up = np.isin(lbl, keep[keep > 0])
    if horizon_rows is not None:
        up &= np.arange(H)[:, None] <= np.asarray(horizon_rows, np.float64)[None, :]
    if lidar_pixels is not None:
        p = np.asarray(lidar_pixels, dtype=np.float64)
        u, v = np.floor(p[:, 0]).astype(np.int64), np.floor(p[:, 1]).astype(np.int64)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        up[v[ok], u[ok]] = False
    return up


def sky_mask(image_rgb: np.ndarray, cfg: SkyMaskConfig = SkyMaskConfig(), *,
             horizon_rows: Optional[np.ndarray] = None, lidar_pixels: Optional[np.ndarray] = None,
             exposure_class: Optional[str] = None, source: Optional[str] = None) -> np.ndarray:
    """Sky pixels of one image.

    Args:
        image_rgb: (H, W, 3) uint8, RGB channel order, at least 8 x 8.
        cfg: thresholds and the working resolution.
        horizon_rows: optional (W,) float, per image column the row below which nothing is sky (the
            horizon with a margin; ``pipelines.sky_evidence.horizon_rows`` computes it from the
            calibration). Rows may lie outside the image.
        lidar_pixels: optional (N, 2) float pixel coordinates (u, v) of lidar returns projected into
            this image (``pipelines.sky_evidence.lidar_pixels``); those outside the image are ignored.
        exposure_class: optional "day", "night" or "dim" (``keyframe_exposure`` of all the cameras of
            the moment); by default this image's own ``exposure``.
        source: the image's file name, for error messages only.
    Returns:
        (H, W) bool, True where the pixel is sky; all False when no region qualifies.
    Raises:
        DataError: on an input that is not an (H, W, 3) uint8 array, or evidence of the wrong shape.
    """
    image_rgb = _checked(image_rgb, horizon_rows, lidar_pixels, source)
    if exposure_class not in (None, "day", "night", "dim"):
        raise DataError(source, f"exposure_class: expected day, night or dim, got {exposure_class!r}")
    stages = _working_mask(image_rgb, horizon_rows, lidar_pixels, cfg, exposure_class)
    if not stages["sky"].any():
        return np.zeros(image_rgb.shape[:2], bool)
    return _upsample(stages, image_rgb, horizon_rows, lidar_pixels, cfg)


def _checked(image_rgb, horizon_rows, lidar_pixels, source) -> np.ndarray:
    _check_image(image_rgb, source)
    _check_evidence(horizon_rows, lidar_pixels, image_rgb.shape[1], source)
    bgr = image_rgb[:, :, ::-1]
    if not image_rgb.flags.c_contiguous and bgr.flags.c_contiguous:
        # a channel-reversed view of a BGR buffer (what pipelines.cameras hands on) is welcome: OpenCV
        # swaps the channels several times faster than numpy copies the strided view
        image_rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(image_rgb)


def sky_masks(images_rgb: Sequence[np.ndarray], cfg: SkyMaskConfig = SkyMaskConfig(), *,
              horizon_rows: Optional[Sequence[Optional[np.ndarray]]] = None,
              lidar_pixels: Optional[Sequence[Optional[np.ndarray]]] = None,
              sources: Optional[Sequence[Optional[str]]] = None) -> List[np.ndarray]:
    """``sky_mask`` of the cameras of one moment (a keyframe's six), with the exposure class taken
    from all of them together (``keyframe_exposure``) and each image's working copy made once.
    ``horizon_rows``, ``lidar_pixels`` and ``sources``: per image, as ``sky_mask`` takes them."""
    n = len(images_rgb)
    horizon_rows = list(horizon_rows) if horizon_rows is not None else [None] * n
    lidar_pixels = list(lidar_pixels) if lidar_pixels is not None else [None] * n
    sources = list(sources) if sources is not None else [None] * n
    if not (len(horizon_rows) == len(lidar_pixels) == len(sources) == n):
        raise DataError(None, f"sky_masks: {n} images but {len(horizon_rows)} horizons, {len(lidar_pixels)} "
                              f"lidar pixel sets and {len(sources)} sources")
    images = [_checked(im, hr, lp, src) for im, hr, lp, src in zip(images_rgb, horizon_rows, lidar_pixels, sources)]
    frames = [_frame(im, hr, lp, cfg) for im, hr, lp in zip(images, horizon_rows, lidar_pixels)]
    if not frames:
        return []
    kind = exposure(np.concatenate([f.luminance.ravel() for f in frames]), cfg)
    out = []
    for im, hr, lp, f in zip(images, horizon_rows, lidar_pixels, frames):
        stages = _working_mask(im, hr, lp, cfg, kind, f)
        out.append(_upsample(stages, im, hr, lp, cfg) if stages["sky"].any() else np.zeros(im.shape[:2], bool))
    return out
