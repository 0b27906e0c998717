"""Sky masks from one image, unsupervised (no labels, no learned weights), with what prep knows besides.

A sky pixel is one whose ray leaves the scene: blue sky, clouds, white or grey overcast, haze, an
overexposed sky. The photometric rendering loss ignores those pixels (nothing there for a Gaussian to
explain). The mask is computed offline; prep adds two pieces of geometry when it has them
(``pipelines/sky_evidence.py`` computes both):

- the **horizon** from the camera's calibration: on a road nothing below the horizon is sky (a margin
  of a few degrees allows for pitch and slopes);
- the **lidar returns** projected into the image (the aggregated sweeps): a pixel a return hits is a
  surface, and so are the rows between the rings that cross one surface, the pixels above them that
  continue its colour without an edge (a wall rises above the lidar's top ring), and a smooth region at
  least half of which they cover (a white wall in the sun looks like an overexposed sky);
- the **lidar's misses**: the directions in which the keyframe's beams met nothing. A surface does not
  continue upwards through them, and a smooth region the lidar's surface runs into is not that
  surface where its colour is nearer the colour at the misses than at the hits (a dark sky beside a
  dark wall at night: one smooth region, two colours), nor, by night, where it is blue and bluer than
  the surface near it (a city's night sky above the lidar's top ring, beside an unlit canopy).

Without them (a single photo), the mask comes from the image alone. The method, at a reduced working
resolution (``sky_measures`` measures, ``sky_regions`` decides the regions):

1. **Day or night** is a property of the whole image (or of a keyframe's cameras together): its median
   and bright-end luminance, never the darkness of one region. By day the sky is among the bright parts
   of the image, so a dark canopy or a forested hill reaching the top of the frame is not a candidate
   however smooth it is; by night it is on the unlit side. A dim image is tried by day first (by night
   when that finds nothing); a night image both by night and by day, and the larger sky is kept (an
   overcast sky lit by the city is a night image's brightest part); a night image's boundary band is
   decided on a box-filtered copy (a box half as wide as the night pass's blur), whichever pass found
   its sky.
2. **Candidates**: pixels above the horizon, not a lidar surface, smooth (the fine-scale detail below a
   threshold that rises with the image's noise, no colour edge), on the sky's side of the brightness
   split (Otsu on the whole image by day, above the horizon by night, with an absolute floor) and, by
   day, not foliage-coloured. Clouds,
   haze and overcast pass: none of the tests asks for blue.
3. **Seeds**: connected regions of candidates that cover a small share of the image at least, end
   above the bottom band, are not cracked into cells (a facade's texture is; a lidar hit is no crack)
   and, by day, are brighter than the rest of the image. The main seed is the largest and smoothest
   that touches the top border (with the lidar given, a blue one below a canopy may do); another region
   joins it when its colour lies on the main seed's colour field or among its colours, when it is blue
   (the sky between clouds), or when it is a white or grey cloud brighter than a blue main seed and
   beside it. By night the seed keeps only its pixels within ``sky_tolerance`` of its own colour field
   and no nearer the local colour of what is surely not sky than that field (the test growth applies:
   an unlit wall or canopy in one smooth region with a dark sky), connected to the top border (its
   first ``night_top_rows`` rows), and only its blue parts (an unlit canopy overhead is as dark and
   smooth as the night sky; a city's night sky is blue).
4. **Growth**: every pixel gets two reference colours, the local sky colour (a quadratic field fitted
   to the sky plus its local departures: clouds, haze, the gradient from horizon to zenith) and the
   local colour of what is surely not sky. A smooth pixel within ``sky_tolerance`` of its sky reference,
   nearer to it than to the other and connected to the seeds joins the sky, as does smooth blue by day
   and, by night, a blue pocket of such pixels that the seeds cannot reach (sky between a crown, its
   trunk and a facade).
   Holes the sky surrounds that are not textured (a cloud's core, the sun's glare) become sky.
5. **Full resolution**: the mask is resized; in a band ``refine_band`` working pixels wide around its
   boundary each pixel is re-decided by the sky's reference and the colour of what is surely not sky
   right beside it (``band_other_sigma``; the working cells next to the sky and on an edge left out,
   which area averaging blends with it) and kept when connected to the mask, so a canopy's edge and
   the sky between twigs land on the pixel. A night image's band is decided on a box-filtered copy,
   and holes the sky surrounds up to the box's area are filled. An image at least 2 x
   ``refine_steps`` working widths wide (1600 px: the paper preset) is refined as a pyramid: the band
   at a whole fraction of the size first, then at full size within ``refine_fine_band`` pixels of
   that level's boundary. The horizon and every lidar hit are applied at full resolution too.

The mask excludes sky from a loss, so a wall called sky costs supervision while a missed sky pixel
costs little: the thresholds err towards "not sky", and an image with no qualifying region gets an
all-False mask. ``benchmarks/bench_sky.py`` measures it on the synthetic world and on hand-labelled
real frames; ``docs/prep.md`` has the figures.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence

import cv2
import numpy as np

from tacocc.errors import DataError

from . import sky_measures as measure
from . import sky_regions as region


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
    night_blue_b: float = -1.0  # by night a pixel of such a region with b* below this ...
    night_blue_margin: float = 4.0  # ... and this much below the local b* of the lidar's surface is not it;
    # by night, too, the seed's parts are blue (mean b* below night_blue_b), and so are the pockets of
    # growth apart from the seed that join the sky, of night_pocket_px pixels at least
    night_pocket_px: int = 4
    night_top_rows: int = 2  # the night seed reaches within this many working rows of the top (the blur's reach)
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
    refine_steps: int = 4  # an image at least twice this many working widths wide is refined at 1/f of its
    # size first, f the whole number of these it holds, ...
    refine_fine_band: int = 2  # ... and then within this many of that level's pixels of its boundary
    band_other_sigma: float = 2.0  # Gaussian sigma (working pixels) of the not-sky colour the band meets, ...
    band_other_weight: float = 0.2  # ... alone where this much weight of it is near, faded into the wide one below
    band_box_scale: float = 0.75  # a noisy image's band is decided on a box filter of half-width this
    # times blur_sigma working pixels (half the night pass's blur: a wider box smears the boundary)


def _check_image(image_rgb: np.ndarray, source: Optional[str]) -> None:
    if not isinstance(image_rgb, np.ndarray):
        raise DataError(source, f"image_rgb: expected a numpy array, got {type(image_rgb).__name__}")
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise DataError(source, f"image_rgb: expected shape (H, W, 3), got {image_rgb.shape}")
    if image_rgb.dtype != np.uint8:
        raise DataError(source, f"image_rgb: expected dtype uint8, got {image_rgb.dtype}")
    if image_rgb.shape[0] < 8 or image_rgb.shape[1] < 8:
        raise DataError(source, f"image_rgb: {image_rgb.shape[1]}x{image_rgb.shape[0]} is too small (8x8 at least)")


def _check_evidence(
    horizon_rows: Optional[np.ndarray],
    lidar_pixels: Optional[np.ndarray],
    width: int,
    source: Optional[str],
    lidar_misses: Optional[np.ndarray] = None,
) -> None:
    if horizon_rows is not None:
        h = np.asarray(horizon_rows)
        if h.shape != (width,) or not np.issubdtype(h.dtype, np.number):
            raise DataError(
                source, f"horizon_rows: expected ({width},) numbers (one row per image column), got shape {h.shape}"
            )
    for name, pixels in (("lidar_pixels", lidar_pixels), ("lidar_misses", lidar_misses)):
        if pixels is not None:
            p = np.asarray(pixels)
            if p.ndim != 2 or p.shape[1] != 2 or not np.issubdtype(p.dtype, np.number):
                raise DataError(source, f"{name}: expected (N, 2) pixel coordinates (u, v), got shape {p.shape}")


def working_luminance(image_rgb: np.ndarray, cfg: SkyMaskConfig = SkyMaskConfig()) -> np.ndarray:
    """(h, w) float32 L of the image at the working resolution (what ``exposure`` looks at)."""
    H, W = image_rgb.shape[:2]
    w = min(cfg.work_width, W)
    h = max(8, int(round(H * w / W)))
    small = (
        cv2.resize(np.ascontiguousarray(image_rgb), (w, h), interpolation=cv2.INTER_AREA)
        if (w, h) != (W, H)
        else image_rgb
    )
    return measure.to_lab(small)[..., 0]


def keyframe_exposure(images_rgb, cfg: SkyMaskConfig = SkyMaskConfig()) -> str:
    """``exposure`` of the cameras of one moment taken together: day or night holds for all six, and a
    wall lit by the headlights in one of them does not make the night a day."""
    return exposure(np.concatenate([working_luminance(im, cfg).ravel() for im in images_rgb]), cfg)


def exposure(L: np.ndarray, cfg: SkyMaskConfig = SkyMaskConfig()) -> str:
    """ "day", "night" or "dim", from an image's L channel (any size): a property of the whole image
    (its median and its bright end), never of one dark region such as a canopy. A dim image (dusk,
    overcast, an unlit side street) is looked at by day first."""
    median, bright = measure.percentile(L, [50.0, 95.0])
    if (
        median >= cfg.night_median_l
        or (median >= cfg.dark_median_l and bright >= cfg.night_bright_l)
        or bright >= cfg.day_bright_l
    ):
        return "day"
    if median < cfg.dark_median_l and bright < cfg.dark_bright_l:
        return "night"
    return "dim"


def _tolerance(h: int, w: int, has_horizon: bool, cfg: SkyMaskConfig) -> np.ndarray:
    """(h, 1) the sky tolerance per row: tighter in the bottom third when no horizon says where the
    ground begins (a distant road at night, a pale wall at dusk come close to the sky's colour)."""
    tol = np.full((h, 1), cfg.sky_tolerance, np.float32)
    if not has_horizon:
        tol[int(round(h * (1.0 - cfg.low_frac))) :] *= cfg.low_tolerance_scale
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
    miss: np.ndarray  # (h, w) bool: the lidar's beams passed and met nothing, and no surface is there
    has_horizon: bool
    full_h: int  # the working image's rows; h is fewer where the horizon crops the rows below it off
    luminance: np.ndarray  # (full_h, w) L of the whole working image (for the exposure)


def _frame(
    image_rgb: np.ndarray,
    horizon_rows: Optional[np.ndarray],
    lidar_pixels: Optional[np.ndarray],
    cfg: SkyMaskConfig,
    lidar_misses: Optional[np.ndarray] = None,
) -> _Frame:
    H, W = image_rgb.shape[:2]
    w = min(cfg.work_width, W)
    h = max(8, int(round(H * w / W)))
    small = cv2.resize(image_rgb, (w, h), interpolation=cv2.INTER_AREA) if (w, h) != (W, H) else image_rgb
    raw = measure.to_lab(small)
    # the sensor's noise, measured at full resolution (at the working one texture swamps it), as it is
    # left after area averaging by W / w
    step = max(2, int(np.sqrt(H * W / 40000.0)))  # about 10,000 responses whatever the size
    noise = min(measure.image_noise_sigma(image_rgb, step) * (w / W), cfg.texture_noise_cap)
    texture = measure.texture(raw[..., 0])
    textured = texture >= cfg.texture_threshold + cfg.texture_noise_gain * noise
    if horizon_rows is not None:  # the horizon at each working column, in working rows
        cols = np.minimum(((np.arange(w) + 0.5) * (W / w)).astype(np.int64), W - 1)
        rows = np.arange(h, dtype=np.float64)[:, None]
        below = rows > (np.asarray(horizon_rows, np.float64)[cols][None, :] + 0.5) * (h / H) - 0.5
    else:
        below = np.zeros((h, w), bool)
    hits = region.hit_grid(lidar_pixels, H, W, h, w)
    hit = region.lidar_surface(hits, cfg) if hits is not None else np.zeros((h, w), bool)
    misses = region.hit_grid(lidar_misses, H, W, h, w)
    miss = region.miss_lines(misses, hit) if misses is not None else np.zeros((h, w), bool)
    luminance = raw[..., 0]
    # below the horizon nothing is sky: the passes look at the rows above it only (a few more, in steps
    # of 4 rows, so that the images of a rig share few working sizes)
    open_rows = np.flatnonzero(~below.all(axis=1))
    keep = min(h, max(8, -(-(int(open_rows[-1]) + 4 if len(open_rows) else 0) // 4) * 4))
    if keep < h:
        raw, texture, textured, below, hit, miss = (a[:keep] for a in (raw, texture, textured, below, hit, miss))
    return _Frame(raw, noise, texture, textured, below, hit, miss, horizon_rows is not None, h, luminance)


def _pass(f: _Frame, night: bool, cfg: SkyMaskConfig) -> dict:
    """One pass at the working resolution, for a bright sky by day or a dark one by night: the stages
    by name; ``sky`` is all False when no region qualifies."""
    raw, texture, textured, below, hit, miss, noise = f.raw, f.texture, f.textured, f.below, f.hit, f.miss, f.noise
    h, w = raw.shape[:2]
    image_area = f.full_h * w  # shares of the image are of the whole working image
    L = raw[..., 0]
    lab = cv2.GaussianBlur(raw, (0, 0), cfg.blur_sigma * (1.5 if night else 1.0))
    above = ~below
    if night:
        # a night image is noise at the pixel level: texture, edges and the noise itself are measured on
        # the denoised copy. The sky is not the darkest thing at night (clouds glow with the city's
        # light, unlit trees and walls are darker): it is on the unlit side of the split.
        texture = measure.texture(lab[..., 0])
        noise = measure.noise_sigma(lab[..., 0])
        textured = texture >= cfg.texture_threshold + cfg.texture_noise_gain * noise
        split = measure.otsu(L[above]) if above.any() else cfg.night_max_l
        tone = L <= max(cfg.night_max_l, split)
        edge = measure.gradient(lab) >= cfg.edge_threshold * 0.75
        smooth = ~textured & ~edge
        foliage = np.zeros((h, w), bool)
    else:
        split = measure.otsu(f.luminance.ravel())
        tone = L >= max(cfg.day_min_l, cfg.day_split_scale * split)
        a, b = raw[..., 1], raw[..., 2]
        foliage = (a < 0) & (b > 0) & (np.hypot(a, b) >= cfg.foliage_chroma)
        tone &= ~foliage
        # the gradient of the unblurred image: a blur spreads a wall's edge against the sky into a ramp
        # as gentle as the sky's own change from horizon to zenith
        edge = measure.gradient(raw) >= cfg.edge_threshold
        smooth = ~textured & ~edge
    candidate = tone & smooth & above
    lone = np.zeros((h, w), bool)
    if hit.any():
        # a surface continues upwards and through its smooth region from hits of a few pixels at least:
        # a lone return (a speck of dust, a stray far echo) hides its own pixel only
        n, lbl, stats, _ = cv2.connectedComponentsWithStats(hit.astype(np.uint8), connectivity=8)
        solid = np.take(stats[:, cv2.CC_STAT_AREA] >= cfg.min_surface_px, lbl) & hit
        lone = hit & ~solid
        # (where the lidar's beams passed and met nothing, the surface has ended)
        hit = hit | region.surface_above(lab, solid, edge | miss, cfg)
        # a smooth region that runs into the lidar's surface without an edge is that surface, also
        # above the lidar's top ring (a wall seen higher than the lidar reaches), unless the beams
        # that crossed it missed as often as they hit
        _, n, lbl, _ = region.components(candidate, edge.astype(np.uint8))
        area = np.bincount(lbl.ravel(), minlength=n)
        seen = np.bincount(lbl[solid], minlength=n)
        missed = np.bincount(lbl[miss], minlength=n)
        surface = (seen >= cfg.lidar_region_frac * np.maximum(area, 1)) & (missed < seen)
        surface[0] = False
        joins = np.take(surface, lbl) & candidate & ~hit
        if joins.any() and (night or miss.any()):
            surface_local = measure.normalised_blur(lab, solid, cfg.reference_sigma)  # for both tests below
            if miss.any():
                joins &= ~region.like_misses(lab, surface_local, miss, cfg.reference_sigma)
            if night and joins.any():
                # at night few edges part a dark sky from dark trees and walls, and one smooth region can
                # span the frame, mostly the lidar's surface; a city's night sky is bluer than what it lights
                joins &= ~region.bluer_than_surface(lab, surface_local[0], cfg.night_blue_b, cfg.night_blue_margin)
        hit = hit | joins
    candidate &= ~hit
    # the main seed is smoother still: a surface's texture, faint at this resolution, shows in a window
    strict = candidate & (cv2.medianBlur(texture, 5) < cfg.seed_texture + cfg.texture_noise_gain * noise)
    surface = hit & ~lone  # what the lidar shows to be a surface, beyond the pixels it hits
    out = dict(
        sky=np.zeros((h, w), bool),
        night=night,
        noise=noise,
        split=split,
        below=below,
        hit=hit,
        surface=surface,
        candidate=candidate,
        sky_ref=None,
        other_ref=None,
        size=(w, f.full_h),
    )
    seed = region.seeds(lab, candidate, strict, edge, texture, noise, night, cfg, f.luminance, hit)
    # surely not sky: textured (by day), below the horizon, a lidar surface (a lone hit's colour says
    # nothing: it may be the sky's), or well on the far side of the split
    if night:
        far_side = L > max(cfg.night_max_l, split) * 1.5
    else:
        far_side = (L < 0.7 * max(cfg.day_min_l, cfg.day_split_scale * split)) | textured | foliage
    other = below | surface | far_side
    other_ref = None
    if night and seed.any():
        # a dark wall in the dark merges with the sky where no edge parts them; its colour does not
        # lie on the sky's field (fitted robustly, so on the sky, the larger part), or lies nearer the
        # local colour of what is surely not sky than that field (the test growth applies)
        other_ref = measure.other_reference(lab, other, cfg)
        d_field = measure.norm3(lab - measure.sky_field(lab, seed, cfg))
        pure = seed & (d_field < cfg.sky_tolerance) & (d_field <= cfg.reference_ratio * measure.norm3(lab - other_ref))
        # connected to the top border, and blue: an unlit canopy overhead is as dark and smooth as the night
        # sky, and its own colour field (it can be the larger part), but a city's night sky is blue. "The top"
        # is a band of rows: where the lidar surface's blurred region takes the top row, a slot of sky
        # between two crowns starts one row lower
        n, lbl = cv2.connectedComponents(pure.astype(np.uint8), connectivity=4)
        on_top = np.zeros(n, bool)
        on_top[lbl[: cfg.night_top_rows]] = True
        on_top &= _mean_per_label(lbl, n, lab[..., 2]) < cfg.night_blue_b
        on_top[0] = False
        seed = np.take(on_top, lbl)
    out["seed"] = seed
    if not seed.any():
        return out
    sky = seed
    loose = ~textured
    tolerance = _tolerance(h, w, f.has_horizon, cfg)
    for round_ in range(cfg.grow_rounds):
        if round_ == 0 and other_ref is not None:  # the seed holds no pixel of ``other``: the same reference
            sky_ref = measure.sky_reference(lab, sky, cfg)
        else:
            sky_ref, other_ref = measure.references(lab, sky, other & ~sky, cfg)
        d_sky = measure.norm3(lab - sky_ref)
        d_other = measure.norm3(lab - other_ref)
        inside = loose & ~edge & above & ~hit & (d_sky < tolerance) & (d_sky <= cfg.reference_ratio * d_other)
        if not night:  # smooth blue on the sky's side of the split is sky too, however white the sky grown so far
            inside |= tone & smooth & above & ~hit & (lab[..., 2] < cfg.blue_b)
        inside = inside.astype(np.uint8)
        n, lbl = cv2.connectedComponents(inside, connectivity=4)
        sky = _keep_labels(lbl, n, seed & (inside > 0)) | seed
        if night:
            # pockets of the night sky between crowns, trunks and facades that growth cannot reach from
            # the seed: blue, as the seed is, and not a speck
            area = np.bincount(lbl.ravel(), minlength=n)
            pocket = (area >= cfg.night_pocket_px) & (_mean_per_label(lbl, n, lab[..., 2]) < cfg.night_blue_b)
            pocket[0] = False
            sky |= np.take(pocket, lbl)
    fillable = above & ~hit & ~textured
    if not night:  # by day a hole must be on the sky's side of the brightness split (blue between clouds is)
        fillable &= L >= min(float(measure.percentile(L[sky], 10)), max(cfg.day_min_l, cfg.day_split_scale * split))
    sky = region.fill_holes(sky, fillable, cfg, image_area)
    if sky.any() and sky.sum() <= cfg.max_sky_frac * image_area:
        # the grown sky's own colours for the band at full resolution, against the colour of what is surely
        # not sky right beside it: a wide mean takes in the walls, hills or facades beyond a crown, and tips
        # the band's blended pixels at the crown's edge. The working cells next to the sky and on an edge are
        # left out: area averaging blends them with the sky
        sky_ref = measure.sky_reference(lab, sky, cfg)
        beside = cv2.dilate(sky.view(np.uint8), np.ones((3, 3), np.uint8)) > 0
        surely_other = other & ~beside & ~edge
        if surely_other.any():  # (else growth's reference stands)
            wide = measure.other_reference(lab, surely_other, cfg)
            other_ref = measure.near_reference(lab, surely_other, wide, cfg.band_other_sigma, cfg.band_other_weight)
        if h < f.full_h:  # back to the whole working image: nothing below the rows looked at is sky
            rest = f.full_h - h
            sky, out["surface"] = (_pad_rows(m, rest) for m in (sky, surface))
            # the references' last row repeated (np.pad's "edge", several times faster)
            sky_ref, other_ref = (
                cv2.copyMakeBorder(r, 0, rest, 0, 0, cv2.BORDER_REPLICATE) for r in (sky_ref, other_ref)
            )
        out.update(sky=sky, sky_ref=sky_ref, other_ref=other_ref)
    return out


def _pad_rows(mask: np.ndarray, rest: int) -> np.ndarray:
    """``mask`` (h, w) bool with ``rest`` False rows below it."""
    out = np.zeros((mask.shape[0] + rest, mask.shape[1]), bool)
    out[: mask.shape[0]] = mask
    return out


def _working_mask(
    image_rgb: np.ndarray,
    horizon_rows: Optional[np.ndarray],
    lidar_pixels: Optional[np.ndarray],
    cfg: SkyMaskConfig,
    kind: Optional[str] = None,
    f: Optional[_Frame] = None,
    lidar_misses: Optional[np.ndarray] = None,
) -> dict:
    """The stages of the pass the exposure calls for (a dim image: by day if that finds a sky, else by
    night; a night image: by night if that finds one, else by day), with ``noisy`` set for a night image."""
    f = f or _frame(image_rgb, horizon_rows, lidar_pixels, cfg, lidar_misses)
    kind = kind or exposure(f.luminance, cfg)
    if kind == "day":
        return {**_pass(f, False, cfg), "noisy": False}
    # a dim image is tried by day first; a night one by night first, then by day: an overcast sky lit
    # by the city can be the brightest thing in a night image, not on its unlit side
    first = kind == "night"
    out = _pass(f, first, cfg)
    if not out["sky"].any():
        out = _pass(f, not first, cfg)
    elif first:
        # a night image's sky may be dark (clear, or clouds the city hardly lights) or the brightest
        # thing in it (an overcast sky lit from below): the night pass can settle on a dark corner of
        # the second kind, so the day pass looks too, and the larger sky is kept
        by_day = _pass(f, False, cfg)
        if by_day["sky"].sum() > out["sky"].sum():
            out = by_day
    # a night image is noisy at the pixel level whichever pass found its sky: the band at full
    # resolution is decided on a filtered copy
    out["noisy"] = first
    return out


def _mean_per_label(lbl: np.ndarray, n: int, values: np.ndarray) -> np.ndarray:
    """(n,) float64 mean of ``values`` (h, w) over each label 0..n-1 of ``lbl`` (h, w); 0 for an empty one."""
    area = np.bincount(lbl.ravel(), minlength=n)
    total = np.bincount(lbl.ravel(), weights=values.ravel(), minlength=n)
    return total / np.maximum(area, 1)


def _keep_labels(lbl: np.ndarray, n: int, core: np.ndarray) -> np.ndarray:
    """The pixels of the components (labels 1..n-1 of ``lbl``) that hold a pixel of ``core``: what
    ``np.isin(lbl, np.unique(lbl[core]))`` gives, by a lookup table and without a sort."""
    table = np.zeros(n, bool)
    table[lbl[core]] = True
    table[0] = False
    return np.take(table, lbl)  # twice as fast as table[lbl], the same pixels


def _redecide(
    up: np.ndarray, band: np.ndarray, image_rgb: np.ndarray, stages: dict, has_horizon: bool, cfg: SkyMaskConfig
) -> np.ndarray:
    """``up`` (R, W) bool, a mask of the top R rows of ``image_rgb`` (H, W, 3), with the pixels of
    ``band`` (R, W) re-decided by the local references and kept where connected to what the test keeps
    of ``up``: the same rule at every resolution."""
    H, W = image_rgb.shape[:2]
    R = up.shape[0]
    w, h = stages["size"]
    flat = np.flatnonzero(band > 0)  # (a bool array's nonzeros are found several times faster)
    if not flat.size:
        return up
    rows, cols = np.divmod(flat, W)
    source = image_rgb
    if stages["night"] or stages["noisy"]:
        size = 2 * int(round(cfg.band_box_scale * cfg.blur_sigma * W / w)) + 1
        # the box filter of the rows looked at and enough below them is that of the whole image
        source = cv2.blur(image_rgb[: R + size] if R + size < H else image_rgb, (size, size))
    lab = measure.to_lab(np.take(source[:R].reshape(R * W, 3), flat, axis=0)[:, None, :])[:, 0, :]
    # pixel centres in working-pixel coordinates, where the references live
    r = ((rows + 0.5) * (h / H) - 0.5).astype(np.float32)
    c = ((cols + 0.5) * (w / W) - 0.5).astype(np.float32)
    refs = [measure.bilinear(ref, r, c) for ref in (stages["sky_ref"], stages["other_ref"])]
    d_sky, d_other = measure.norm3(lab - refs[0]), measure.norm3(lab - refs[1])
    tolerance = _tolerance(H, W, has_horizon, cfg)[rows, 0]
    test = (d_sky < tolerance) & (d_sky <= cfg.reference_ratio * d_other)
    core = up.copy()  # the mask where the band's test agrees: what a band pixel must reach
    core.reshape(R * W)[flat] &= test
    up = up.copy()
    up.reshape(R * W)[flat] = test
    n, lbl = cv2.connectedComponents(up.view(np.uint8), connectivity=8)
    kept = _keep_labels(lbl, n, core)
    if stages["night"] or stages["noisy"]:
        # one noisy pixel's test says little, and the box makes its neighbours' tests err with it: specks
        # the sky surrounds, up to the box's own area, are sky
        kept = _fill_specks(kept, size * size)
    return kept


def _fill_specks(mask: np.ndarray, max_px: int) -> np.ndarray:
    """``mask`` (R, W) bool with its holes of at most ``max_px`` pixels (4-connected, not touching the
    border) filled."""
    n, lbl, stats, _ = cv2.connectedComponentsWithStats((~mask).view(np.uint8), connectivity=4)
    R, W = mask.shape
    x, y = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
    inner = (x > 0) & (y > 0) & (x + stats[:, cv2.CC_STAT_WIDTH] < W) & (y + stats[:, cv2.CC_STAT_HEIGHT] < R)
    fill = inner & (stats[:, cv2.CC_STAT_AREA] <= max_px)
    fill[0] = False
    return mask | np.take(fill, lbl)


def _band(mask: np.ndarray, radius: int) -> np.ndarray:
    """(h, w) uint8: 1 within ``radius`` pixels of the mask's boundary."""
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)
    m8 = mask.astype(np.uint8)
    return cv2.dilate(m8, k) - cv2.erode(m8, k)


def _rows_reached(mask: np.ndarray, band: Optional[np.ndarray], H: int) -> int:
    """Rows of an (H, .) image that the (h, .) mask or its band fill when resized by INTER_NEAREST (which
    takes row y from row floor(y h / H)); 0 when both are empty."""
    reach = mask.any(axis=1) if band is None else mask.any(axis=1) | (band > 0).any(axis=1)
    rows = np.flatnonzero(reach)
    if not len(rows):
        return 0
    return min(H, -(-(int(rows[-1]) + 1) * H // mask.shape[0]) + 1)


def _to_level(
    mask: np.ndarray,
    band: Optional[np.ndarray],
    image_rgb: np.ndarray,
    stages: dict,
    has_horizon: bool,
    cfg: SkyMaskConfig,
) -> np.ndarray:
    """The mask resized to ``image_rgb``'s size (nearest), its ``band`` (at the mask's size) re-decided."""
    H, W = image_rgb.shape[:2]
    out = np.zeros((H, W), bool)
    R = _rows_reached(mask, band, H)
    if R == 0:
        return out
    up = (cv2.resize(mask.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0)[:R]
    if band is not None:
        up = _redecide(
            up, cv2.resize(band, (W, H), interpolation=cv2.INTER_NEAREST)[:R], image_rgb, stages, has_horizon, cfg
        )
    out[:R] = up
    return out


def _refine_factor(W: int, w: int, cfg: SkyMaskConfig) -> int:
    """The whole factor f of an image W wide whose band is re-decided at 1/f of its size first (1: none):
    at least twice ``refine_steps`` working widths wide, the number of those it holds (a whole factor,
    so that the area filter averages f x f blocks, which is fast)."""
    if cfg.refine_band <= 0 or cfg.refine_steps <= 1 or W < 2 * cfg.refine_steps * w:
        return 1
    return W // (cfg.refine_steps * w)


def _upsample(
    stages: dict,
    image_rgb: np.ndarray,
    horizon_rows: Optional[np.ndarray],
    lidar_pixels: Optional[np.ndarray],
    cfg: SkyMaskConfig,
) -> np.ndarray:
    """The working mask at full resolution, its boundary band re-decided pixel by pixel by the local
    references (at night on a box-filtered copy: one noisy pixel says little). Only the band's pixels
    are converted to Lab, so the cost grows with the length of the boundary, not with the image; only
    the rows down to the lowest the mask or its band reaches are looked at (below them nothing is sky).

    Far above the working resolution (at least twice ``refine_steps`` times it, a factor f of whole
    ``refine_steps`` working widths) the band is re-decided at 1/f of the full resolution first, and
    then at full resolution only within ``refine_fine_band`` pixels of that level's boundary, as a
    pyramid does: the wide band's pixels are many more at full resolution than a boundary can move there."""
    H, W = image_rgb.shape[:2]
    sky = stages["sky"]
    w, h = stages["size"]
    has_horizon = horizon_rows is not None
    if cfg.refine_band <= 0 or (w, h) == (W, H):
        up = _to_level(sky, None, image_rgb, stages, has_horizon, cfg)
    elif _refine_factor(W, w, cfg) > 1:
        f = _refine_factor(W, w, cfg)
        mid_image = cv2.resize(image_rgb, (-(-W // f), -(-H // f)), interpolation=cv2.INTER_AREA)
        mid = _to_level(sky, _band(sky, cfg.refine_band), mid_image, stages, has_horizon, cfg)
        up = _to_level(mid, _band(mid, cfg.refine_fine_band), image_rgb, stages, has_horizon, cfg)
    else:
        up = _to_level(sky, _band(sky, cfg.refine_band), image_rgb, stages, has_horizon, cfg)
    R = _rows_reached(up, None, H)
    if horizon_rows is not None:
        up[:R] &= np.arange(R)[:, None] <= np.asarray(horizon_rows, np.float64)[None, :]
    if lidar_pixels is not None:
        p = np.asarray(lidar_pixels, dtype=np.float64)
        u, v = np.floor(p[:, 0]).astype(np.int64), np.floor(p[:, 1]).astype(np.int64)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < R)
        up[v[ok], u[ok]] = False
    return up


def sky_mask(
    image_rgb: np.ndarray,
    cfg: SkyMaskConfig = SkyMaskConfig(),
    *,
    horizon_rows: Optional[np.ndarray] = None,
    lidar_pixels: Optional[np.ndarray] = None,
    lidar_misses: Optional[np.ndarray] = None,
    exposure_class: Optional[str] = None,
    source: Optional[str] = None,
) -> np.ndarray:
    """Sky pixels of one image.

    Args:
        image_rgb: (H, W, 3) uint8, RGB channel order, at least 8 x 8.
        cfg: thresholds and the working resolution.
        horizon_rows: optional (W,) float, per image column the row below which nothing is sky (the
            horizon with a margin; ``tacocc_prep.sky_evidence.horizon_rows`` computes it from the
            calibration). Rows may lie outside the image.
        lidar_pixels: optional (N, 2) float pixel coordinates (u, v) of lidar returns projected into
            this image (``tacocc_prep.sky_evidence.lidar_pixels``); those outside the image are ignored.
        lidar_misses: optional (K, 2) float pixel coordinates of the directions in which the lidar's
            beams met nothing (``tacocc_prep.sky_evidence.CameraEvidence.miss_pixels``): a surface the
            lidar shows does not continue through them.
        exposure_class: optional "day", "night" or "dim" (``keyframe_exposure`` of all the cameras of
            the moment); by default this image's own ``exposure``.
        source: the image's file name, for error messages only.
    Returns:
        (H, W) bool, True where the pixel is sky; all False when no region qualifies.
    Raises:
        DataError: on an input that is not an (H, W, 3) uint8 array, or evidence of the wrong shape.
    """
    image_rgb = _checked(image_rgb, horizon_rows, lidar_pixels, source, lidar_misses)
    if exposure_class not in (None, "day", "night", "dim"):
        raise DataError(source, f"exposure_class: expected day, night or dim, got {exposure_class!r}")
    stages = _working_mask(image_rgb, horizon_rows, lidar_pixels, cfg, exposure_class, lidar_misses=lidar_misses)
    if not stages["sky"].any():
        return np.zeros(image_rgb.shape[:2], bool)
    return _upsample(stages, image_rgb, horizon_rows, lidar_pixels, cfg)


def _checked(image_rgb, horizon_rows, lidar_pixels, source, lidar_misses=None) -> np.ndarray:
    _check_image(image_rgb, source)
    _check_evidence(horizon_rows, lidar_pixels, image_rgb.shape[1], source, lidar_misses)
    bgr = image_rgb[:, :, ::-1]
    if not image_rgb.flags.c_contiguous and bgr.flags.c_contiguous:
        # a channel-reversed view of a BGR buffer (what tacocc_prep.cameras hands on) is welcome: OpenCV
        # swaps the channels several times faster than numpy copies the strided view
        image_rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(image_rgb)


def sky_masks(
    images_rgb: Sequence[np.ndarray],
    cfg: SkyMaskConfig = SkyMaskConfig(),
    *,
    horizon_rows: Optional[Sequence[Optional[np.ndarray]]] = None,
    lidar_pixels: Optional[Sequence[Optional[np.ndarray]]] = None,
    sources: Optional[Sequence[Optional[str]]] = None,
    lidar_misses: Optional[Sequence[Optional[np.ndarray]]] = None,
) -> List[np.ndarray]:
    """``sky_mask`` of the cameras of one moment (a keyframe's six), with the exposure class taken
    from all of them together (``keyframe_exposure``) and each image's working copy made once.
    ``horizon_rows``, ``lidar_pixels``, ``lidar_misses`` and ``sources``: per image, as ``sky_mask``
    takes them."""
    n = len(images_rgb)
    horizon_rows = list(horizon_rows) if horizon_rows is not None else [None] * n
    lidar_pixels = list(lidar_pixels) if lidar_pixels is not None else [None] * n
    lidar_misses = list(lidar_misses) if lidar_misses is not None else [None] * n
    sources = list(sources) if sources is not None else [None] * n
    if not (len(horizon_rows) == len(lidar_pixels) == len(lidar_misses) == len(sources) == n):
        raise DataError(
            None,
            f"sky_masks: {n} images but {len(horizon_rows)} horizons, {len(lidar_pixels)} "
            f"lidar pixel sets, {len(lidar_misses)} miss sets and {len(sources)} sources",
        )
    images = [
        _checked(im, hr, lp, src, lm)
        for im, hr, lp, src, lm in zip(images_rgb, horizon_rows, lidar_pixels, sources, lidar_misses)
    ]
    frames = [_frame(im, hr, lp, cfg, lm) for im, hr, lp, lm in zip(images, horizon_rows, lidar_pixels, lidar_misses)]
    if not frames:
        return []
    kind = exposure(np.concatenate([f.luminance.ravel() for f in frames]), cfg)
    out = []
    for im, hr, lp, f in zip(images, horizon_rows, lidar_pixels, frames):
        stages = _working_mask(im, hr, lp, cfg, kind, f)
        out.append(_upsample(stages, im, hr, lp, cfg) if stages["sky"].any() else np.zeros(im.shape[:2], bool))
    return out
