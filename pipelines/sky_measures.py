"""Measurements of an image at the sky mask's working resolution (``tacocc_prep.sky``): Lab colour, the
sensor's noise, colour gradients, fine-scale texture, Otsu's brightness split, luminance histograms, and
the smooth colour fields and local reference colours the mask grows by. Plain functions on arrays;
shapes are (h, w) working pixels unless a docstring says otherwise."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Tuple

import cv2
import numpy as np

if TYPE_CHECKING:
    from .sky import SkyMaskConfig


def sum3(x: np.ndarray) -> np.ndarray:
    """``x.sum(-1)`` of an (..., 3) array, summed in the order numpy's reduction takes, so bit for bit
    the same (tested), without the reduction's per-pixel overhead."""
    return x[..., 0] + x[..., 1] + x[..., 2]


def norm3(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` of an (..., 3) array, bit for bit (tested)."""
    return np.sqrt(sum3(x * x))


def median(values: np.ndarray) -> np.floating:
    """``np.median`` of an array (flattened), to the bit (tested), without its overhead: a mask's many
    small regions each take a few medians, and np.median's own checks cost more than the partition."""
    a = np.asarray(values).ravel()
    n = a.size
    if n == 0:
        return np.median(a)  # nan, with numpy's warning
    k = n // 2
    if n % 2:
        return np.partition(a, k)[k]
    part = np.partition(a, [k - 1, k])
    # np.median takes the mean of the middle two in the array's own float type
    return (part[k - 1] + part[k]) / (a.dtype.type(2) if a.dtype.kind == "f" else 2)


def percentile(values: np.ndarray, q):
    """``np.percentile(values, q)`` (its default linear method) of a float array (flattened), to the bit
    (tested), for a number or a sequence of numbers ``q`` in 0..100. np.percentile partitions the whole
    array around its minimum and maximum too, which costs more than a millisecond on the 86,400 working
    pixels of a keyframe's six cameras; here a large array's order statistics come from a histogram of
    its values and a sort of the one or two bins that hold them."""
    a = np.asarray(values).ravel()
    qs = np.atleast_1d(np.asarray(q, dtype=np.float64))
    n = a.size
    if n == 0 or a.dtype.kind != "f" or qs.ndim != 1 or not ((qs >= 0) & (qs <= 100)).all():
        return np.percentile(a, q)  # numpy's own answer (and errors) where this shortcut does not apply
    virtual = (n - 1) * (qs / 100)  # numpy's linear method: the virtual index and its neighbours
    prev = np.floor(virtual)
    nxt = prev + 1
    top = virtual >= n - 1
    prev[top], nxt[top] = n - 1, n - 1
    gamma = virtual - prev
    ranks = np.concatenate([prev, nxt]).astype(np.int64)
    stats = _order_statistics(a, ranks)
    if stats is None:  # NaN or inf: numpy's rules for them
        return np.percentile(a, q)
    below, above = stats[: len(qs)], stats[len(qs) :]
    diff = (above - below).astype(np.float64)  # in the array's type, as numpy's _lerp subtracts
    out = below.astype(np.float64) + diff * gamma
    high = gamma >= 0.5
    out[high] = above[high].astype(np.float64) - diff[high] * (1 - gamma[high])
    return out if np.ndim(q) else out[0]


def _order_statistics(a: np.ndarray, ranks: np.ndarray):
    """The values of rank ``ranks`` (0-based) in the sorted (N,) float array ``a`` (its dtype), or None
    when ``a`` holds a NaN or an infinity. Up to 20,000 values one partition; above, the bins of a
    2048-bin histogram of the values (monotone in the value, so a rank's value lies in the bin where the
    running count passes it) and a sort of the values in the bins wanted."""
    lo, hi = a.min(), a.max()
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return None
    if a.size <= 20000 or lo == hi:
        return np.partition(a, np.unique(ranks))[ranks]
    bins = 2048
    b = ((a - lo) * (bins / (float(hi) - float(lo)))).astype(np.int64)
    np.minimum(b, bins - 1, out=b)
    ends = np.cumsum(np.bincount(b, minlength=bins))
    of = np.searchsorted(ends, ranks, "right")  # the bin of each rank
    wanted = np.unique(of)
    take = np.zeros(bins, bool)
    take[wanted] = True
    chosen = np.sort(a[np.take(take, b)])  # the wanted bins' values, in bin order (and so in value order)
    starts = np.concatenate([[0], ends[:-1]])  # values in the bins before each bin
    kept = np.where(take, ends - starts, 0)
    kept_before = np.cumsum(kept) - kept  # of those, the ones in ``chosen``
    return chosen[ranks - starts[of] + kept_before[of]]


def pixels_of(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, C) the pixels of ``image`` (h, w, C) where ``mask`` (h, w) is True, row-major: ``image[mask]``,
    which numpy gathers element by element, several times slower than taking whole rows of a flat view."""
    return np.take(image.reshape(-1, image.shape[-1]), np.flatnonzero(mask), axis=0)


def to_lab(rgb_u8: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb_u8.astype(np.float32) * np.float32(1.0 / 255.0), cv2.COLOR_RGB2Lab)


def noise_sigma(L: np.ndarray, step: int = 2) -> float:
    """Per-pixel noise of an L image (Immerkaer's mask, median absolute response: robust to texture
    and edges while they cover under half the image), the mask evaluated at every ``step``-th pixel of
    every ``step``-th row (a median of many thousand responses needs no more)."""
    h, w = L.shape
    if h < 3 or w < 3:
        return 0.0
    c = L[1 : h - 1 : step, 1 : w - 1 : step]
    n, m = c.shape

    def at(dy, dx):
        return L[1 + dy : 1 + dy + step * (n - 1) + 1 : step, 1 + dx : 1 + dx + step * (m - 1) + 1 : step]

    response = (
        4 * c - 2 * (at(-1, 0) + at(1, 0) + at(0, -1) + at(0, 1)) + (at(-1, -1) + at(-1, 1) + at(1, -1) + at(1, 1))
    )
    return float(median(np.abs(response))) / (6.0 * 0.6745)


def image_noise_sigma(image_rgb: np.ndarray, step: int = 2) -> float:
    """``noise_sigma`` of the (H, W, 3) uint8 image's grey L (0..100), to the bit what it gives on the
    whole grey image: the grey value is per pixel, so where ``step`` >= 4 only the rows the mask reads
    (three around every ``step``-th) are converted, each set of rows a strided slice of the image."""
    H, W = image_rgb.shape[:2]
    if H < 3 or W < 3:
        return 0.0

    def grey(rgb):
        return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32) * np.float32(
            100.0 / 255.0
        )

    if step < 4:
        from . import sky_kernels
        from .lidar import compiled as numba_switch

        if numba_switch.AVAILABLE:  # the responses in one loop from the grey bytes: the same float32 values
            grey_u8 = cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2GRAY)
            responses = sky_kernels.noise_responses(grey_u8, step, np.float32(100.0 / 255.0))
            return float(median(responses)) / (6.0 * 0.6745)
        return noise_sigma(grey(image_rgb), step)
    n = len(range(1, H - 1, step))  # centre rows 1, 1 + step, ...; the rows above and below them
    above, centre, below = (grey(image_rgb[k::step][:n]) for k in (0, 1, 2))
    m = len(range(1, W - 1, step))

    def at(rows, dx):
        return rows[:, 1 + dx : 1 + dx + step * (m - 1) + 1 : step]

    response = (
        4 * at(centre, 0)
        - 2 * (at(above, 0) + at(below, 0) + at(centre, -1) + at(centre, 1))
        + (at(above, -1) + at(above, 1) + at(below, -1) + at(below, 1))
    )
    return float(median(np.abs(response))) / (6.0 * 0.6745)


def gradient(lab: np.ndarray) -> np.ndarray:
    """(h, w) colour gradient magnitude, Lab units per pixel."""
    gx = cv2.Sobel(lab, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(lab, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt(sum3(gx * gx + gy * gy)) * np.float32(0.125)


def texture(L: np.ndarray) -> np.ndarray:
    """(h, w) fine-scale detail |L - blur(L)|, median-filtered: one edge line (a pole, a roof) is no
    texture, a pattern is. The border is padded by point reflection (2 L0 - L1, ...), which continues
    a ramp: a mirror would fold the sky's gradient from horizon to zenith into detail along the top."""
    p = 3
    pad = cv2.copyMakeBorder(L, p, p, p, p, cv2.BORDER_REFLECT_101)
    pad[:p] = 2 * pad[p] - pad[:p]
    pad[-p:] = 2 * pad[-p - 1] - pad[-p:]
    pad[:, :p] = 2 * pad[:, p : p + 1] - pad[:, :p]
    pad[:, -p:] = 2 * pad[:, -p - 1 : -p] - pad[:, -p:]
    detail = np.abs(L - cv2.GaussianBlur(pad, (0, 0), 1.0)[p:-p, p:-p])
    return cv2.medianBlur(detail, 3)


def otsu(values: np.ndarray) -> float:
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


def smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian blur of ``sigma`` (>= 2) working pixels, taken at half the resolution and resized
    back: the references it feeds vary on the scale of sigma, and this costs an eighth."""
    h, w = x.shape[:2]
    if min(h, w) < 8:
        return cv2.GaussianBlur(x, (0, 0), sigma)
    half = cv2.resize(x, ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_AREA)
    return cv2.resize(cv2.GaussianBlur(half, (0, 0), sigma / 2), (w, h), interpolation=cv2.INTER_LINEAR)


def normalised_blur(lab: np.ndarray, weight: np.ndarray, sigma: float) -> Tuple[np.ndarray, np.ndarray]:
    """Gaussian-weighted mean colour of the pixels in ``weight`` around every pixel, and the weight
    there (0 where no such pixel is near)."""
    wf = weight.astype(np.float32)
    # channel by channel: numpy broadcasts a (h, w, 1) factor over three channels one pixel at a time,
    # some twenty times slower than three whole-plane products (the same values)
    both = smooth(cv2.merge([c * wf for c in cv2.split(lab)] + [wf]), sigma)
    *means, w = cv2.split(both)
    d = np.maximum(w, 1e-6)
    return cv2.merge([m / d for m in means]), w


def quadratic_design(h: int, w: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N, 6) quadratic monomials of normalised coordinates (x, y in [-1, 1] across the working image).
    A sky changes with elevation, whose lines of equal value bend in a pinhole image (hence x^2, xy)."""
    x = cols * np.float32(2.0 / max(w - 1, 1)) - 1.0
    y = rows * np.float32(2.0 / max(h - 1, 1)) - 1.0
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], -1)


def sky_field(lab: np.ndarray, region: np.ndarray, cfg: SkyMaskConfig) -> np.ndarray:
    """(h, w, 3) a quadratic colour field per Lab channel fitted to ``region`` (robust: refitted on its
    inliers), evaluated everywhere: the sky's slow change from horizon to zenith."""
    h, w = region.shape
    pixels = np.flatnonzero(region)
    pixels = pixels[:: max(1, pixels.size // cfg.max_fit_pixels)]
    design = grid_design(h, w)
    A = np.take(design, pixels, axis=0).astype(np.float64)  # quadratic_design of their rows and columns
    b = np.take(lab.reshape(h * w, 3), pixels, axis=0).astype(np.float64)

    def solve(A_, b_):  # normal equations with a tiny ridge: a one-row region stays solvable
        AtA = A_.T @ A_
        AtA.flat[:: AtA.shape[0] + 1] += 1e-6 * max(len(A_), 1)  # the diagonal (np.diag_indices_from costs more)
        return np.linalg.solve(AtA, A_.T @ b_)

    coef = solve(A, b)
    used = np.ones(len(A), bool)
    for _ in range(2):
        keep = norm3(A @ coef - b) < cfg.sky_tolerance
        if keep.sum() < 4 * A.shape[1] or np.array_equal(keep, used):
            break  # too few inliers, or the rows of the last fit again: the same coefficients
        inliers = np.flatnonzero(keep)  # whole rows taken: a boolean index gathers element by element
        coef = solve(np.take(A, inliers, axis=0), np.take(b, inliers, axis=0))
        used = keep
    return (design @ coef.astype(np.float32)).reshape(h, w, 3)


@functools.lru_cache(maxsize=8)
def grid_design(h: int, w: int) -> np.ndarray:
    """(h * w, 6) float32 ``quadratic_design`` of every working pixel, row-major; read-only, shared by every
    image of this working size (a keyframe's six cameras share one)."""
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    design = quadratic_design(h, w, rows.ravel(), cols.ravel())
    design.flags.writeable = False
    return design


def sky_reference(lab: np.ndarray, sky: np.ndarray, cfg: SkyMaskConfig) -> np.ndarray:
    """(h, w, 3) the local sky colour: the sky's quadratic field plus the local mean of the sky pixels'
    departures from it (clouds, haze), fading away from them."""
    field = sky_field(lab, sky, cfg)
    weight = sky.astype(np.float32)
    planes, fields = cv2.split(lab), cv2.split(field)  # channel by channel, as in normalised_blur
    both = smooth(cv2.merge([(c - f) * weight for c, f in zip(planes, fields)] + [weight]), cfg.reference_sigma)
    *departures, w = cv2.split(both)
    d = w + np.float32(cfg.reference_fade)
    return cv2.merge([f + m / d for f, m in zip(fields, departures)])


def references(lab: np.ndarray, sky: np.ndarray, other: np.ndarray, cfg: SkyMaskConfig):
    """(h, w, 3) local sky and not-sky reference colours (``sky_reference``; the local mean colour of
    the not-sky pixels, their global mean where none is near)."""
    return sky_reference(lab, sky, cfg), other_reference(lab, other, cfg)


def other_reference(lab: np.ndarray, other: np.ndarray, cfg: SkyMaskConfig) -> np.ndarray:
    """(h, w, 3) the local colour of what is surely not sky: the Gaussian-weighted mean colour of the
    ``other`` pixels, their global mean where none is near (1e6 where there are none)."""
    ref, w = normalised_blur(lab, other, cfg.reference_sigma)
    far = w < 1e-3
    if far.any():
        ref[far] = pixels_of(lab, other).mean(axis=0) if other.any() else np.float32(1e6)
    return ref


def near_reference(
    lab: np.ndarray, region: np.ndarray, wide_ref: np.ndarray, sigma: float, full_weight: float
) -> np.ndarray:
    """(h, w, 3) the mean colour of the ``region`` (h, w) pixels close to each pixel of ``lab`` (h, w, 3)
    (Gaussian-weighted with ``sigma``, a few pixels), faded linearly into ``wide_ref`` (h, w, 3) where
    their weight is below ``full_weight``: ``wide_ref`` itself where none is near."""
    ref, weight = normalised_blur(lab, region, sigma)
    share = np.minimum(weight * np.float32(1.0 / full_weight), np.float32(1.0))
    planes, wide = cv2.split(ref), cv2.split(wide_ref)  # channel by channel, as in normalised_blur
    return cv2.merge([share * p + (1 - share) * q for p, q in zip(planes, wide)])


def histogram(L: np.ndarray) -> np.ndarray:
    """(512,) counts of L in bins of 100 / 512."""
    return np.bincount(np.clip((L.ravel() * 5.12).astype(np.int64), 0, 511), minlength=512)


def median_without(hist: np.ndarray, values: np.ndarray) -> float:
    """The median (to a bin of 0.2) of the values ``hist`` counts, less ``values`` (a part of them)."""
    rest = hist - histogram(values)
    cum = np.cumsum(rest)
    if cum[-1] <= 0:
        return 0.0
    return (int(np.searchsorted(cum, (cum[-1] + 1) / 2.0)) + 0.5) / 5.12


def bilinear(image: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(h, w, 3) float32 image sampled at (N,) fractional rows and columns (edges replicated) -> (N, 3):
    OpenCV's remap, with the N samples laid out as rows of 1024 (remap's maps are at most 32767 long)."""
    n = len(r)
    cols = 1024
    rows = max(1, -(-n // cols))
    map_x = np.zeros(rows * cols, np.float32)
    map_y = np.zeros(rows * cols, np.float32)
    map_x[:n], map_y[:n] = c, r
    out = cv2.remap(
        image, map_x.reshape(rows, cols), map_y.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return out.reshape(rows * cols, -1)[:n]
