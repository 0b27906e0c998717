"""The regions of a sky mask (``tacocc_prep.sky``): where the lidar shows a surface, the seed regions that
must be one smooth sky, and the holes the sky surrounds. Plain functions on (h, w) working-resolution
arrays; the thresholds come from ``tacocc_prep.sky.SkyMaskConfig``."""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional

import cv2
import numpy as np

from . import sky_measures as measure

if TYPE_CHECKING:
    from .sky import SkyMaskConfig


def hit_grid(lidar_pixels: Optional[np.ndarray], H: int, W: int, h: int, w: int) -> Optional[np.ndarray]:
    """(h, w) int32 count of the lidar hits (N, 2) pixel (u, v) of an H x W image per working pixel, or
    None. One numba loop (``sky_kernels.hit_counts``) where numba imports, else ``hit_grid_numpy``; the
    same counts."""
    if lidar_pixels is None:
        return None
    from . import sky_kernels
    from .lidar import compiled as numba_switch

    if numba_switch.AVAILABLE:
        return sky_kernels.hit_counts(np.asarray(lidar_pixels), H, W, h, w)
    return hit_grid_numpy(lidar_pixels, H, W, h, w)


def hit_grid_numpy(lidar_pixels: np.ndarray, H: int, W: int, h: int, w: int) -> np.ndarray:
    """``hit_grid`` in whole-array steps (the numpy twin of ``sky_kernels.hit_counts``)."""
    p = np.asarray(lidar_pixels)
    # each column to float64 on its own (not the whole (N, 2) array first), the products in place
    u, v = p[:, 0].astype(np.float64), p[:, 1].astype(np.float64)
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    if not ok.all():
        u, v = u[ok], v[ok]
    cu = (u * (w / W)).astype(np.int64)
    np.minimum(cu, w - 1, out=cu)
    cell = (v * (h / H)).astype(np.int64)
    np.minimum(cell, h - 1, out=cell)
    cell *= w
    cell += cu
    return np.bincount(cell, minlength=h * w).reshape(h, w).astype(np.int32)


def lidar_surface(hits: np.ndarray, cfg: SkyMaskConfig) -> np.ndarray:
    """(h, w) bool: the pixels the lidar shows to be a surface. A return hits a pixel; the rings of a
    spinning lidar cross a surface in lines a few rows apart, and the rows between two hit lines are
    the same surface, so gaps up to ``lidar_gap_px`` rows (and a column) are closed. Above the top-most
    hit nothing is closed: a sky above a wall stays a candidate, while the wall between its rings does not."""
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (3, cfg.lidar_gap_px))
    hit = (hits > 0).astype(np.uint8)
    return (cv2.morphologyEx(hit, cv2.MORPH_CLOSE, k, borderType=cv2.BORDER_CONSTANT, borderValue=0) | hit) > 0


def miss_lines(misses: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """(h, w) bool: where the lidar's beams met nothing, from ``misses`` (h, w) counts of missed directions
    per pixel, less the lidar's ``surface``. The directions are a beam's firings, a little further apart
    than the pixels at a working resolution: gaps of up to two columns along a row are closed, so that
    a missed beam is an unbroken line across the sky."""
    m = (misses > 0).astype(np.uint8)
    k = np.ones((1, 3), np.uint8)
    closed = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k, borderType=cv2.BORDER_CONSTANT, borderValue=0) | m
    return (closed > 0) & ~surface


def like_misses(lab: np.ndarray, surface_local, miss: np.ndarray, sigma: float) -> np.ndarray:
    """(h, w) bool: the pixels whose colour is nearer to the local colour where the lidar's beams met
    nothing (``miss``) than to the local colour of the surface it hit (``surface_local``: the
    ``measure.normalised_blur`` of ``lab`` over the surface, (reference, weight)), both Gaussian-weighted
    means of ``lab`` (h, w, 3) with ``sigma``; False where no miss is near. The lidar labels the pixels it
    samples, and the colours carry the labels to those it does not (a dark sky beside a dark wall at
    night: one smooth region, two colours)."""
    if not miss.any():
        return np.zeros(miss.shape, bool)
    miss_ref, w_miss = measure.normalised_blur(lab, miss, sigma)
    surface_ref, w_surface = surface_local
    near = w_miss >= 1e-3
    closer = measure.norm3(lab - miss_ref) < measure.norm3(lab - surface_ref)
    return near & (closer | (w_surface < 1e-3))


def bluer_than_surface(lab: np.ndarray, surface_ref: np.ndarray, blue_b: float, margin: float) -> np.ndarray:
    """(h, w) bool: the pixels whose b* is below ``blue_b`` (blue) and ``margin`` below the local b* of
    the lidar's surface (``surface_ref`` (h, w, 3), its local colour, as ``like_misses`` takes it). Lab's
    b* runs from blue (< 0) to yellow: a night sky lit by a city is blue, the trees, walls and roads its
    light falls on are not."""
    b = lab[..., 2]
    return (b < blue_b) & (b < surface_ref[..., 2] - margin)


def surface_above(lab: np.ndarray, surface: np.ndarray, edge: np.ndarray, cfg: SkyMaskConfig) -> np.ndarray:
    """(h, w) bool: the pixels above the lidar's top-most surface pixel of each column that continue
    that surface: an unbroken run upwards with no edge and a colour within ``surface_tolerance`` of
    the surface's top (a wall rises above the lidar's top ring; its roofline or a change of colour
    ends it)."""
    h, w = surface.shape
    # only a surface at least three columns wide continues: at the working resolution a pole is a
    # column of the sky's own colour, which would run up to the top of the frame
    surface = cv2.erode(surface.astype(np.uint8), np.ones((1, 3), np.uint8), borderType=cv2.BORDER_REPLICATE) > 0
    has = surface.any(axis=0)
    top = np.where(has, surface.argmax(axis=0), h)
    cols = np.arange(w)
    ref = lab[np.minimum(top, h - 1), cols]
    rows = np.arange(h)[:, None]
    above = (rows < top[None, :]) & has[None, :]
    same = ~edge & (measure.norm3(lab - ref[None, :, :]) < cfg.surface_tolerance)
    run = np.cumprod((same | ~above)[::-1], axis=0)[::-1].astype(bool)
    return run & above


def components(mask: np.ndarray, edge: np.ndarray):
    """Components of ``mask`` with its one-pixel cracks closed, but never across an edge."""
    s8 = mask.astype(np.uint8)
    joined = (cv2.morphologyEx(s8, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) & ~edge) | s8
    n, lbl, stats, _ = cv2.connectedComponentsWithStats(joined, connectivity=4)
    return joined, n, lbl, stats


def seeds(
    lab: np.ndarray,
    candidate: np.ndarray,
    strict: np.ndarray,
    edge: np.ndarray,
    texture: np.ndarray,
    noise: float,
    night: bool,
    cfg: SkyMaskConfig,
    luminance: np.ndarray,
    hit: np.ndarray,
) -> np.ndarray:
    """The candidate pixels of the regions that pass the size, crack, texture and brightness tests and
    belong to one sky (below). A region is a component of the candidates with one-pixel cracks closed
    (never across an edge): a textured wall breaks into flat cells with faint seams, which closing
    joins into one cracked region."""
    h, w = candidate.shape
    full_h = luminance.shape[0]  # the whole working image, of which these rows may be the top part
    area_all = full_h * w
    L = lab[..., 0]
    joined, n, lbl, stats = components(candidate, edge.astype(np.uint8))
    top = set(np.unique(lbl[0][joined[0] > 0]).tolist())
    hist = measure.histogram(luminance)
    seed = np.zeros((h, w), bool)
    passed, at_top, sizes = [], [], []
    for t in range(1, n):
        area = stats[t, cv2.CC_STAT_AREA]
        # small regions may join a main seed (a sky split by poles and branches), never be one
        if t == 0 or area < cfg.min_part_frac * cfg.min_seed_frac * area_all or area > cfg.max_sky_frac * area_all:
            continue
        if stats[t, cv2.CC_STAT_TOP] + stats[t, cv2.CC_STAT_HEIGHT] > full_h * (1.0 - cfg.bottom_frac):
            continue  # smooth from the top border into the bottom band: a wall in front of the camera
        # the region's own box: the tests read its pixels only (in the same order as the whole image's)
        y0, x0 = stats[t, cv2.CC_STAT_TOP], stats[t, cv2.CC_STAT_LEFT]
        box = (slice(y0, y0 + stats[t, cv2.CC_STAT_HEIGHT]), slice(x0, x0 + stats[t, cv2.CC_STAT_WIDTH]))
        region_box = lbl[box] == t
        flat_box = region_box & candidate[box]
        crack = 1.0 - (flat_box.sum() + (region_box & hit[box]).sum()) / area  # a lidar hit is no crack of a texture
        detail = float(measure.median(texture[box][flat_box]))
        limit = cfg.seed_texture + cfg.texture_noise_gain * noise
        # a main seed must be smooth throughout; a part that joins it (a pocket of sky between trees,
        # crossed by twigs) may be less so, for it must also have the main one's colour
        # it touches the top border, or, where the lidar says what is a surface, it is blue (the sky
        # seen below a canopy that fills the top of the frame)
        high = t in top or (hit.any() and not night and float(measure.median(lab[box][..., 2][flat_box])) < cfg.blue_b)
        main_ok = high and crack <= cfg.max_crack_frac and detail < limit
        if not main_ok and (crack > cfg.max_part_crack_frac or detail >= cfg.part_texture_scale * limit):
            continue
        mean_l = float(L[box][flat_box].mean())
        gap = mean_l - measure.median_without(hist, L[box][region_box])  # against the rest of the whole image
        if night or gap >= cfg.brightness_margin:  # by day the sky is brighter than the rest
            strict_box = region_box & strict[box]
            part = np.zeros((h, w), bool)
            part[box] = strict_box if main_ok and strict_box.any() else flat_box
            passed.append(part)
            at_top.append(main_ok)
            sizes.append(int(flat_box.sum()))
    if not any(at_top):
        return seed
    # One sky: the main seed touches the top border and is the largest and smoothest such region (a blue
    # one counts double: no other large smooth region of a street scene is blue); another region, at the
    # top or below it (the sky between clouds, or split by a tree or a pole), joins only if its colour
    # lies on the main one's field or among its colours. A sunlit white wall beside a blue sky is a
    # region of its own, far off that field; the parts of a sky split by a tree lie on it.
    score = [
        f.sum()
        * (2.0 if lab[..., 2][f].mean() < cfg.blue_b else 1.0)
        / (float(measure.median(texture[f])) + cfg.texture_noise_gain * noise + 0.05)
        * (1.0 if up else 0.0)
        for f, up in zip(passed, at_top)
    ]
    best = int(np.argmax(score))
    main = passed[best]
    if sizes[best] < cfg.min_seed_frac * area_all:
        return seed
    seed |= main
    if len(passed) > 1:
        field = measure.sky_field(lab, main, cfg)
        main_colours = measure.pixels_of(lab, main)
        palette = main_colours[:: max(1, int(main.sum()) // 256)]  # the main seed's colours
        main_l = float(measure.median(main_colours[:, 0]))
        main_blue = float(measure.median(main_colours[:, 2])) < cfg.blue_b
        reach = np.ones((2 * cfg.cloud_reach + 1,) * 2, np.uint8)
        left = [f for f in passed if f is not main]
        for _ in range(3):  # a cloud may touch a part that joined before it
            near = cv2.dilate(seed.astype(np.uint8), reach) > 0
            rest = []
            for f in left:
                colours = measure.pixels_of(lab, f)
                on_field = measure.median(measure.norm3(colours - measure.pixels_of(field, f))) < cfg.seed_consistency
                colour = np.median(colours, axis=0)
                in_palette = measure.norm3(palette - colour).min() < cfg.seed_consistency
                blue = not night and colour[2] < cfg.blue_b  # blue between white clouds: sky all the same
                # a white or grey cloud beside a blue sky (across the edge between them), brighter than it
                cloud = (
                    not night
                    and main_blue
                    and np.hypot(colour[1], colour[2]) < cfg.cloud_chroma
                    and colour[0] >= main_l
                    and (f & near).any()
                )
                if on_field or in_palette or blue or cloud:
                    seed |= f
                else:
                    rest.append(f)
            if len(rest) == len(left):
                break
            left = rest
    return seed


def fill_holes(sky: np.ndarray, fillable: np.ndarray, cfg: SkyMaskConfig, area_all: int) -> np.ndarray:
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
        a = lbl[max(0, -dy) : h - max(0, dy), max(0, -dx) : w - max(0, dx)]
        b = lbl[max(0, dy) : h - max(0, -dy), max(0, dx) : w - max(0, -dx)]
        nb_sky = sky[max(0, dy) : h - max(0, -dy), max(0, dx) : w - max(0, -dx)]
        edge = (a > 0) & (b != a)
        total += np.bincount(a[edge], minlength=n)
        touching += np.bincount(a[edge], weights=nb_sky[edge], minlength=n)
    ok = (touching >= cfg.surround_frac * np.maximum(total, 1)) & (total > 0)
    ok &= stats[:, cv2.CC_STAT_AREA] < cfg.hole_area_frac * area_all
    ok[0] = False
    return sky | np.take(ok, lbl)
