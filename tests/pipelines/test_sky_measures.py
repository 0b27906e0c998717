"""The sky mask's measurements (``tacocc_prep.sky_measures``): the fast forms against the plain numpy they
replace (bit for bit: the masks must not move), and the invariants they rest on."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from tacocc_prep import sky_measures as measure
from tacocc_prep.sky import SkyMaskConfig

CFG = SkyMaskConfig()


def _lab(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lab = np.empty((h, w, 3), np.float32)
    lab[..., 0] = rng.uniform(0, 100, (h, w))
    lab[..., 1:] = rng.uniform(-40, 40, (h, w, 2))
    return lab


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_median_is_numpys_to_the_bit(dtype):
    rng = np.random.default_rng(1)
    for n in list(range(1, 40)) + [255, 256, 1000, 1001, 9000]:
        values = (rng.standard_normal(n) * 30).astype(dtype)
        if n % 3 == 0:  # ties
            values = np.round(values)
        got, want = measure.median(values), np.median(values)
        assert got == want and np.asarray(got).dtype == np.asarray(want).dtype, n


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n", [1, 2, 7, 1000, 20000, 20001, 86400])
def test_percentile_is_numpys_to_the_bit(dtype, n):
    # both paths: one partition up to 20,000 values, the histogram's bins above; spread values, ties,
    # a long tail (most values in a few bins) and a constant array
    rng = np.random.default_rng(n)
    for values in (
        rng.uniform(0, 100, n),
        rng.integers(0, 5, n).astype(float),
        rng.uniform(0, 1, n) ** 6 * 100,
        np.full(n, 3.3),
    ):
        values = values.astype(dtype)
        for q in (0, 10, 50, 95, 100, 33.3, 99.99, [50.0, 95.0], [10, 90, 0.5]):
            got, want = measure.percentile(values, q), np.percentile(values, q)
            assert np.shape(got) == np.shape(want) and np.asarray(got).dtype == np.asarray(want).dtype
            np.testing.assert_array_equal(got, want)


def test_percentile_of_a_hand_counted_case_and_numpys_rules_for_the_rest():
    # 10th percentile of 0..10 (11 values): virtual index 1.0 -> 1; 95th: 9.5 -> between 9 and 10
    values = np.arange(11, dtype=np.float32)[::-1].copy()
    assert measure.percentile(values, 10) == 1.0
    np.testing.assert_array_equal(measure.percentile(values, [95.0, 50.0]), [9.5, 5.0])
    with_nan = np.array([1.0, np.nan, 3.0])
    assert np.isnan(measure.percentile(with_nan, 50)) and np.isnan(np.percentile(with_nan, 50))
    with pytest.raises(ValueError):
        measure.percentile(values, 101)  # numpy's own error


def test_median_of_a_hand_counted_case_and_of_nothing():
    assert measure.median(np.array([5.0, 1.0, 4.0, 2.0], np.float32)) == np.float32(3.0)  # (2 + 4) / 2
    assert measure.median(np.array([[7, 3], [9, 1], [5, 5]])) == 5.0  # flattened: 1 3 5 5 7 9
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert np.isnan(measure.median(np.zeros(0, np.float32)))


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_pixels_of_is_the_boolean_index(channels):
    rng = np.random.default_rng(2)
    image = rng.standard_normal((17, 23, channels)).astype(np.float32)
    mask = rng.random((17, 23)) < 0.4
    np.testing.assert_array_equal(measure.pixels_of(image, mask), image[mask])
    view = image[2:15, 3:20]  # a view whose rows are not contiguous with each other
    np.testing.assert_array_equal(measure.pixels_of(view, mask[2:15, 3:20]), view[mask[2:15, 3:20]])
    assert measure.pixels_of(image, np.zeros((17, 23), bool)).shape == (0, channels)


def _normalised_blur_broadcast(lab, weight, sigma):
    wf = weight.astype(np.float32)
    both = measure.smooth(np.concatenate([lab * wf[..., None], wf[..., None]], axis=2), sigma)
    w = both[..., 3]
    return both[..., :3] / np.maximum(w, 1e-6)[..., None], w


def _sky_reference_broadcast(lab, sky, cfg):
    field = measure.sky_field(lab, sky, cfg)
    weight = sky.astype(np.float32)
    both = measure.smooth(
        np.concatenate([(lab - field) * weight[..., None], weight[..., None]], axis=2), cfg.reference_sigma
    )
    return field + both[..., :3] / (both[..., 3] + np.float32(cfg.reference_fade))[..., None]


@pytest.mark.parametrize("shape", [(90, 160), (37, 61), (6, 9)])
def test_channel_by_channel_blurs_equal_the_broadcast_forms_bit_for_bit(shape):
    lab = _lab(*shape)
    region = np.zeros(shape, bool)
    region[: shape[0] // 2, 1:] = True
    mean, w = measure.normalised_blur(lab, region, CFG.reference_sigma)
    want_mean, want_w = _normalised_blur_broadcast(lab, region, CFG.reference_sigma)
    np.testing.assert_array_equal(mean, want_mean)
    np.testing.assert_array_equal(w, want_w)
    np.testing.assert_array_equal(measure.sky_reference(lab, region, CFG), _sky_reference_broadcast(lab, region, CFG))


def test_normalised_blur_of_one_colour_is_that_colour_wherever_it_reaches():
    lab = np.empty((40, 64, 3), np.float32)
    lab[:] = (61.0, -3.0, 12.0)
    lab[25:] = (10.0, 30.0, -30.0)  # another colour outside the weighted pixels
    region = np.zeros((40, 64), bool)
    region[:20] = True
    mean, w = measure.normalised_blur(lab, region, CFG.reference_sigma)
    reached = w > 0.05
    assert reached[:20].all() and not reached[-3:].any()
    np.testing.assert_allclose(mean[reached], np.broadcast_to((61.0, -3.0, 12.0), mean[reached].shape), atol=1e-3)


def test_sky_field_recovers_a_quadratic_sky_and_ignores_a_wall_in_it():
    h, w = 60, 100
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    x, y = cols * (2.0 / (w - 1)) - 1.0, rows * (2.0 / (h - 1)) - 1.0
    lab = np.stack([70 + 8 * y - 3 * x * x, -2 + x * y, -20 + 5 * y * y], -1).astype(np.float32)
    truth = lab.copy()
    region = np.zeros((h, w), bool)
    region[:40] = True
    lab[5:15, 40:50] = (20.0, 10.0, 10.0)  # a patch far off the field (beyond sky_tolerance): the refit drops it
    field = measure.sky_field(lab, region, CFG)
    np.testing.assert_allclose(field, truth, atol=2e-3)
    # the fit reads every pixel's design row from the cached grid design: the same numbers as building it
    pixels = np.flatnonzero(region)
    r, c = np.divmod(pixels, w)
    np.testing.assert_array_equal(
        measure.grid_design(h, w)[pixels], measure.quadratic_design(h, w, r.astype(np.float32), c.astype(np.float32))
    )


def test_other_reference_is_the_local_mean_near_the_not_sky_pixels_and_their_global_mean_far():
    lab = _lab(40, 64, seed=3)
    other = np.zeros((40, 64), bool)
    other[30:, :20] = True  # the top right corner lies far from every not-sky pixel
    ref = measure.other_reference(lab, other, CFG)
    local, weight = measure.normalised_blur(lab, other, CFG.reference_sigma)
    near = weight >= 1e-3
    assert near[35, 10] and not near[0, -1]
    np.testing.assert_array_equal(ref[near], local[near])
    np.testing.assert_array_equal(ref[~near], np.broadcast_to(lab[other].mean(axis=0), ref[~near].shape))
    # the growth's pair of references carries the same one
    np.testing.assert_array_equal(measure.references(lab, ~other, other, CFG)[1], ref)
    assert (measure.other_reference(lab, np.zeros((40, 64), bool), CFG) == np.float32(1e6)).all()


def test_near_reference_is_the_near_colour_faded_into_the_wide_one_by_its_weight():
    """One colour in the left columns: beside them the near reference is that colour, far from them the
    wide reference, and in between the two mixed in the share weight / full_weight (the weight that
    ``normalised_blur`` gives), fading monotonically away from the region."""
    h, w, sigma, full = 20, 60, 2.0, 0.2
    near, far = np.float32((30.0, 5.0, -5.0)), np.float32((60.0, -10.0, 20.0))
    lab = np.zeros((h, w, 3), np.float32)
    lab[:, :10] = near
    lab[:, 10:] = (90.0, 0.0, 0.0)  # not in the region: never part of the near colour
    region = np.zeros((h, w), bool)
    region[:, :10] = True
    wide = np.broadcast_to(far, (h, w, 3)).copy()
    ref = measure.near_reference(lab, region, wide, sigma, full)
    np.testing.assert_allclose(ref[:, :10], np.broadcast_to(near, (h, 10, 3)), atol=1e-3)
    np.testing.assert_allclose(ref[:, 30:], wide[:, 30:], atol=1e-3)
    weight = measure.normalised_blur(lab, region, sigma)[1]
    share = np.minimum(weight / full, 1.0)[..., None]
    np.testing.assert_allclose(ref, share * near + (1 - share) * far, atol=1e-3)
    assert 0.05 < share[10, 13, 0] < 0.95  # a pixel really in between
    L = ref[10, :, 0]
    assert (np.diff(L) >= -1e-4).all() and L[0] < 30.01 and L[-1] > 59.99
