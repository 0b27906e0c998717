"""The sky mask before prep used the horizon and the lidar (the previous `pipelines/sky.py`, kept verbatim
below this note as the baseline of `bench_sky.py`; nothing else imports it).

Sky masks from one image, unsupervised: no labels, no learned weights.

The photometric rendering loss ignores sky pixels (nothing there for a Gaussian to explain); the masks
are computed offline from the images alone. The method, at a reduced working resolution:

1. Lab colour; the colour gradient of a lightly blurred copy marks edges, and the median fine-scale
   detail ``|L - blur(L)|`` marks texture (walls, foliage, gravel have it; a sky has only noise). The
   texture threshold rises with the image's noise (Immerkaer's estimate), up to a cap.
2. Seeds: 4-connected regions of edge-free, untextured pixels that touch the top border, cover a small
   share of the image at least, stop above the bottom third, are not cracked (a wall's texture splits
   it into flat cells with thin seams between them; a sky has few, wide edges), are not a saturated
   colour and are brighter than the rest of the image. A second pass looks for a night sky the same
   way but dark, darker than the rest and noisy (a stronger blur, texture not asked about); where both
   passes find one, the larger seed wins.
3. A sky colour model: per Lab channel a quadratic polynomial in the pixel position, fitted to the seeds
   with inlier refits. A sky changes slowly across the frame (horizon to zenith), so a low-order field
   fits it while walls, trees and poles do not lie on it. Fit, grow, refit: the mask becomes the
   untextured, model-coloured pixels connected to the seeds; a few steps of growth on colour alone win
   back the band that the texture window eats along edges; specks are opened away and small enclosed
   holes closed. In the bottom third a pixel must match the model twice as closely.
4. Upsampling: the mask is resized to full resolution and, in a band a few working pixels wide around
   its boundary, re-decided pixel by pixel by the same model, so edges land on the pixel.

The mask serves to exclude sky from a loss, so a missed sky pixel costs little and a wall pixel called
sky costs supervision: the thresholds err towards "not sky" (clouds brighter than the model, slits of
sky narrower than about three working pixels and sky enclosed by objects are left out), and an image
with no qualifying region gets an all-False mask. Measured on the synthetic world:
``benchmarks/bench_sky.py``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from tacocc.errors import DataError


@dataclass(frozen=True)
class SkyMaskConfig:
    """Thresholds of :func:`sky_mask`. Colour distances are CIE Lab units (L in 0..100); lengths are
    working pixels unless a name says otherwise. Set on the synthetic world (six generated datasets,
    320 to 1600 pixels wide, day, dusk and night) and on hand-made photo-like images; a camera with
    other noise or other skies may want texture_threshold and model_tolerance looked at."""

    work_width: int = 160  # working resolution across (height keeps the aspect ratio); never upscales
    blur_sigma: float = 1.0  # Gaussian denoising before the edge test
    edge_threshold: float = 2.0  # colour gradient (Lab units per pixel) at and above which a pixel is an edge
    texture_window: int = 3  # median window (3 or 5; other sizes: a mean) of the fine-scale detail
    texture_threshold: float = 0.28  # median |L - blur(L)| at and above which a seed pixel is textured ...
    texture_noise_gain: float = 0.5  # ... plus this times the image's noise at the working resolution ...
    texture_noise_cap: float = 0.4  # ... taken at most this large (a night image is noise, not sky)
    candidate_texture_scale: float = 1.5  # texture threshold of the grown mask, relative to the seeds'
    min_seed_frac: float = 0.005  # a seed region covers at least this share of the image
    max_crack_frac: float = 0.14  # a seed region's share of one-pixel cracks (see _seeds) is at most this
    max_sky_frac: float = 0.85  # a region covering more than this is a wall in front of the camera
    brightness_margin: float = 3.0  # seed mean L minus the median L of the rest of the image, at least
    max_seed_chroma: float = 55.0  # a day seed's mean chroma is below this: no sky is a saturated paint
    night_max_l: float = 22.0  # a night-sky seed has a mean L below this ...
    night_margin: float = 8.0  # ... and is darker than the median of the rest by at least this
    night_blur_scale: float = 1.5  # blur sigma multiplier of the night pass ...
    night_edge_scale: float = 0.75  # ... and its edge threshold multiplier
    model_tolerance: float = 7.0  # Lab distance to the sky model below which a pixel is sky-coloured
    grow_rounds: int = 2  # rounds of fitting the model and growing the mask with it
    robust_iterations: int = 2  # inlier refits within one model fit
    max_fit_pixels: int = 3000  # pixels a fit uses at most (a fixed-stride subsample)
    edge_grow_px: int = 6  # steps of growth into sky-coloured neighbours, texture and edges not asked about
    bottom_frac: float = 1.0 / 3.0  # the bottom band: no seed reaches into it, and sky there must match ...
    bottom_tolerance_scale: float = 0.5  # ... the model within this share of model_tolerance
    open_px: int = 1  # radius of the morphological opening that removes specks
    hole_area_frac: float = 0.002  # enclosed non-sky holes smaller than this share of the image become sky
    refine_band: int = 4  # half-width of the boundary band re-decided at full resolution


def _check_image(image_rgb: np.ndarray, source: Optional[str]) -> None:
    if not isinstance(image_rgb, np.ndarray):
        raise DataError(source, f"image_rgb: expected a numpy array, got {type(image_rgb).__name__}")
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise DataError(source, f"image_rgb: expected shape (H, W, 3), got {image_rgb.shape}")
    if image_rgb.dtype != np.uint8:
        raise DataError(source, f"image_rgb: expected dtype uint8, got {image_rgb.dtype}")
    if image_rgb.shape[0] < 8 or image_rgb.shape[1] < 8:
        raise DataError(source, f"image_rgb: {image_rgb.shape[1]}x{image_rgb.shape[0]} is too small (8x8 at least)")


def _lab(rgb_u8: np.ndarray, sigma: float) -> np.ndarray:
    lab = cv2.cvtColor(rgb_u8.astype(np.float32) * np.float32(1.0 / 255.0), cv2.COLOR_RGB2Lab)
    return cv2.GaussianBlur(lab, (0, 0), sigma) if sigma > 0 else lab


def _sum3(x: np.ndarray) -> np.ndarray:
    """``x.sum(-1)`` of an (..., 3) array, summed in the order numpy's reduction takes, so bit for bit
    the same (tested), without the reduction's per-pixel overhead: about 6x faster on an image."""
    return x[..., 0] + x[..., 1] + x[..., 2]


def _norm3(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` of an (..., 3) array, bit for bit (tested)."""
    return np.sqrt(_sum3(x * x))


def _gradient(lab: np.ndarray) -> np.ndarray:
    """(h, w) colour gradient magnitude, Lab units per pixel."""
    gx = cv2.Sobel(lab, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(lab, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt(_sum3(gx * gx + gy * gy)) * np.float32(0.125)  # a 3x3 Sobel weighs 8 differences


def _texture(L: np.ndarray, window: int) -> np.ndarray:
    detail = np.abs(L - cv2.GaussianBlur(L, (0, 0), 1.0))
    # a median, not a mean: one edge line (a pole, a roof line) is no texture, a pattern is
    return cv2.medianBlur(detail, window) if window in (3, 5) else cv2.blur(detail, (window, window))


_LAPLACE = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def _noise_sigma(image_rgb: np.ndarray) -> float:
    """Per-pixel noise of the full-resolution image, in L units: the median absolute response of
    Immerkaer's noise-estimation mask (robust to texture and edges while they cover under half)."""
    gray = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) * np.float32(100.0 / 255.0)
    response = np.abs(cv2.filter2D(gray, -1, _LAPLACE)[1:-1:2, 1:-1:2])
    return float(np.median(response)) / (6.0 * 0.6745)


def _design(h: int, w: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N, 6) quadratic monomials of normalised coordinates (x, y in [-1, 1] across the working image).
    A sky changes with elevation, whose lines of equal value bend in a pinhole image (hence x^2, xy)."""
    x = cols * np.float32(2.0 / max(w - 1, 1)) - 1.0
    y = rows * np.float32(2.0 / max(h - 1, 1)) - 1.0
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], -1)


@functools.lru_cache(maxsize=8)
def _grid_design(h: int, w: int) -> np.ndarray:
    """(h * w, 6) float32 ``_design`` of every working pixel, row-major; read-only, shared by the fits and
    residuals of every image of this working size (a keyframe's six cameras share one)."""
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    design = _design(h, w, rows.ravel(), cols.ravel())
    design.flags.writeable = False
    return design


def _least_squares(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    # normal equations: 6 unknowns, a few thousand rows; a tiny ridge keeps a one-row seed solvable
    AtA = A.T @ A
    AtA[np.diag_indices_from(AtA)] += 1e-6 * A.shape[0]
    return np.linalg.solve(AtA, A.T @ b)


def _fit_model(lab: np.ndarray, region: np.ndarray, cfg: SkyMaskConfig) -> np.ndarray:
    """(6, 3) polynomial coefficients fitted to ``lab`` over ``region``, refitted on its inliers."""
    h, w = region.shape
    pixels = np.flatnonzero(region)  # row-major, as np.nonzero
    pixels = pixels[:: max(1, pixels.size // cfg.max_fit_pixels)]
    A = _grid_design(h, w)[pixels].astype(np.float64)
    b = lab.reshape(h * w, -1)[pixels].astype(np.float64)
    coef = _least_squares(A, b)
    for _ in range(cfg.robust_iterations):
        keep = _norm3(A @ coef - b) < cfg.model_tolerance
        if keep.sum() < 4 * A.shape[1]:
            break
        coef = _least_squares(A[keep], b[keep])
    return coef.astype(np.float32)


def _residual(lab: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """(h, w) Lab distance of every pixel to the model."""
    h, w = lab.shape[:2]
    diff = lab.reshape(h * w, 3) - _grid_design(h, w) @ coef
    diff *= diff
    return np.sqrt(_sum3(diff)).reshape(h, w)


def _seeds(lab: np.ndarray, smooth: np.ndarray, night: bool, cfg: SkyMaskConfig) -> np.ndarray:
    """Union of the smooth pixels of the top-touching regions that pass the size, crack, brightness and
    colour tests. A region is a component of ``smooth`` with its one-pixel cracks closed: a textured
    wall breaks into flat cells split by faint seams, which closing joins back into one cracked region,
    while a sky's edges are few and wide (objects in front of it)."""
    h, w = smooth.shape
    L = lab[..., 0]
    s8 = smooth.astype(np.uint8)
    joined = cv2.morphologyEx(s8, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) | s8
    n, lbl, stats, _ = cv2.connectedComponentsWithStats(joined, connectivity=4)
    seed = np.zeros((h, w), bool)
    for t in np.unique(lbl[0][joined[0] > 0]):
        area = stats[t, cv2.CC_STAT_AREA]
        if t == 0 or area < cfg.min_seed_frac * h * w or area > cfg.max_sky_frac * h * w:
            continue
        if stats[t, cv2.CC_STAT_TOP] + stats[t, cv2.CC_STAT_HEIGHT] > h * (1.0 - cfg.bottom_frac):
            continue  # smooth from the top border into the bottom band: a wall in front of the camera
        region = lbl == t
        flat = region & smooth
        if not night and 1.0 - flat.sum() / area > cfg.max_crack_frac:  # night noise cracks anything
            continue
        mean_l = float(L[flat].mean())
        gap = mean_l - float(np.median(L[~region]))
        if night:
            ok = mean_l < cfg.night_max_l and gap <= -cfg.night_margin
        else:
            chroma = float(np.sqrt((lab[flat][:, 1:] ** 2).sum(-1)).mean())
            ok = gap >= cfg.brightness_margin and chroma < cfg.max_seed_chroma
        if ok:
            seed |= flat
    return seed


def _clean(sky: np.ndarray, cfg: SkyMaskConfig) -> np.ndarray:
    h, w = sky.shape
    m = sky.astype(np.uint8)
    if cfg.open_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.open_px + 1,) * 2)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    # small enclosed holes (noise, a faint cloud edge) become sky; holes touching the border stay
    n, lbl, stats, _ = cv2.connectedComponentsWithStats(1 - m, connectivity=4)
    x, y, bw, bh, area = (stats[:, i] for i in range(5))
    inner = (x > 0) & (y > 0) & (x + bw < w) & (y + bh < h) & (area < cfg.hole_area_frac * h * w)
    inner[0] = False
    return m.astype(bool) | inner[lbl]


def _working_mask(image_rgb: np.ndarray, cfg: SkyMaskConfig) -> dict:
    """Every stage at the working resolution, by name; ``coef`` is None and ``sky`` all False when no
    region qualifies."""
    H, W = image_rgb.shape[:2]
    w = min(cfg.work_width, W)
    h = max(8, int(round(H * w / W)))
    small = cv2.resize(image_rgb, (w, h), interpolation=cv2.INTER_AREA) if (w, h) != (W, H) else image_rgb
    raw = _lab(small, 0.0)
    # noise left after area averaging by W / w: the texture threshold sits above what noise alone gives
    noise = _noise_sigma(image_rgb) * (w / W)
    texture_threshold = cfg.texture_threshold + cfg.texture_noise_gain * min(noise, cfg.texture_noise_cap)
    out = dict(coef=None, sky=np.zeros((h, w), bool), night=False, noise=noise)
    passes = []
    for night in (False, True):
        lab = cv2.GaussianBlur(raw, (0, 0), cfg.blur_sigma * (cfg.night_blur_scale if night else 1.0))
        edge_free = _gradient(lab) < cfg.edge_threshold * (cfg.night_edge_scale if night else 1.0)
        if night:  # a night sky is as noisy as the sensor gets: its noise is no texture
            smooth = candidate = edge_free
        else:
            texture = _texture(raw[..., 0], cfg.texture_window)
            smooth = edge_free & (texture < texture_threshold)
            candidate = texture < texture_threshold * cfg.candidate_texture_scale
        passes.append((_seeds(lab, smooth, night, cfg), night, lab, candidate))
    # a bright sky by day, a dark one by night: where both passes find one (a lit wall at night, a dark
    # truck by day), the larger seed wins, the day pass on a tie
    seed, night, lab, candidate = max(passes, key=lambda p: (int(p[0].sum()), not p[1]))
    out.update(seed=seed, night=night)
    if not seed.any():
        return out
    bottom = np.arange(h)[:, None] >= int(round(h * (1.0 - cfg.bottom_frac)))
    tol = np.where(bottom, cfg.model_tolerance * cfg.bottom_tolerance_scale, cfg.model_tolerance)
    sky = seed
    for _ in range(cfg.grow_rounds):  # fit, grow, refit on the grown region: the fit reaches further
        coef = _fit_model(lab, sky, cfg)
        resid = _residual(lab, coef)
        inside = (candidate & (resid < tol)).astype(np.uint8)
        _, lbl = cv2.connectedComponents(inside, connectivity=4)
        keep = np.unique(lbl[seed & (inside > 0)])
        sky = np.isin(lbl, keep[keep > 0]) | seed
    # the texture window eats into the sky along its edges: win those pixels back on colour alone,
    # judged unblurred (blur carries a wall's colour into the sky beside it), at night blurred (noise)
    close = (_residual(lab if night else raw, coef) < tol).astype(np.uint8)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    grown = sky.astype(np.uint8)
    for _ in range(cfg.edge_grow_px):
        grown = cv2.dilate(grown, cross) & close
    sky = _clean(sky | grown.astype(bool), cfg)
    if sky.any() and sky.sum() <= cfg.max_sky_frac * h * w:
        out.update(sky=sky, coef=coef)
    return out


def _upsample(sky: np.ndarray, image_rgb: np.ndarray, coef: np.ndarray, night: bool, cfg: SkyMaskConfig) -> np.ndarray:
    """The working mask at full resolution, its boundary band re-decided pixel by pixel by the model
    (at night on a box-filtered copy: one noisy pixel says little). Only the band's pixels are
    converted to Lab, so the cost grows with the length of the boundary, not with the image."""
    H, W = image_rgb.shape[:2]
    h, w = sky.shape
    up = cv2.resize(sky.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR) >= 0.5
    if cfg.refine_band <= 0:
        return up
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.refine_band + 1,) * 2)
    s8 = sky.astype(np.uint8)
    band = cv2.resize(cv2.dilate(s8, k) - cv2.erode(s8, k), (W, H), interpolation=cv2.INTER_NEAREST)
    # flat indices, then rows and columns: np.nonzero's order at a fraction of its cost on a full image
    flat = np.flatnonzero(band)
    if flat.size == 0:
        return up
    rows, cols = np.divmod(flat, W)
    source = image_rgb
    if night:
        size = 2 * int(round(cfg.blur_sigma * cfg.night_blur_scale * W / w)) + 1
        source = cv2.blur(image_rgb, (size, size))
    lab = _lab(np.take(source.reshape(H * W, 3), flat, axis=0)[:, None, :], 0.0)[:, 0, :]
    # full-resolution pixel centres in working-pixel coordinates, where the model lives
    r = ((rows + 0.5) * (h / H) - 0.5).astype(np.float32)
    c = ((cols + 0.5) * (w / W) - 0.5).astype(np.float32)
    bottom = rows >= int(round(H * (1.0 - cfg.bottom_frac)))
    tol = np.where(bottom, cfg.model_tolerance * cfg.bottom_tolerance_scale, cfg.model_tolerance)
    up.reshape(H * W)[flat] = _norm3(lab - _design(h, w, r, c) @ coef) < tol
    return up


def sky_mask(
    image_rgb: np.ndarray, cfg: SkyMaskConfig = SkyMaskConfig(), *, source: Optional[str] = None
) -> np.ndarray:
    """Sky pixels of one image.

    Args:
        image_rgb: (H, W, 3) uint8, RGB channel order, at least 8 x 8.
        cfg: thresholds and the working resolution.
        source: the image's file name, for error messages only.
    Returns:
        (H, W) bool, True where the pixel is sky; all False when no region qualifies.
    Raises:
        DataError: on an input that is not an (H, W, 3) uint8 array.
    """
    _check_image(image_rgb, source)
    bgr = image_rgb[:, :, ::-1]
    if not image_rgb.flags.c_contiguous and bgr.flags.c_contiguous:
        # a channel-reversed view of a BGR buffer (what tacocc_prep.cameras hands on) is welcome: OpenCV
        # swaps the channels several times faster than numpy copies the strided view
        image_rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    image_rgb = np.ascontiguousarray(image_rgb)
    stages = _working_mask(image_rgb, cfg)
    if stages["coef"] is None:
        return np.zeros(image_rgb.shape[:2], bool)
    return _upsample(stages["sky"], image_rgb, stages["coef"], stages["night"], cfg)
