"""The regions of a sky mask on hand-built working-resolution arrays: where the lidar's beams met
nothing, how a surface it hits continues upwards, and which pixels look like its misses."""

from __future__ import annotations

import numpy as np

from tacocc_prep import sky_measures as measure
from tacocc_prep import sky_regions as region
from tacocc_prep.sky import SkyMaskConfig
from tacocc_prep.sky_regions import hit_grid, like_misses, miss_lines, surface_above


def test_miss_lines_close_one_column_gaps_along_a_row_and_leave_the_surface_out():
    misses = np.zeros((6, 12), np.int32)
    misses[2, 1:11:2] = 1  # a missed beam, one direction every other column
    misses[4, 3] = misses[4, 6] = 1  # two directions with a gap of two columns: one line
    misses[5, 2] = misses[5, 6] = 1  # a gap of three: two directions
    surface = np.zeros((6, 12), bool)
    surface[2, 5] = True  # a return in the missed row: no miss there
    out = miss_lines(misses, surface)
    expected = np.zeros((6, 12), bool)
    expected[2, 1:10] = True
    expected[2, 5] = False
    expected[4, 3:7] = True
    expected[5, [2, 6]] = True
    np.testing.assert_array_equal(out, expected)


def test_a_pole_does_not_continue_upwards_a_wall_does():
    """A wall five columns wide and a pole one column wide, both hit from row 10 down, both of the colour
    of what is above them and without an edge: the wall continues to the top border, the pole not."""
    h, w = 16, 20
    lab = np.zeros((h, w, 3), np.float32)
    lab[..., 0] = 50.0
    surface = np.zeros((h, w), bool)
    surface[10:, 2:7] = True  # the wall
    surface[10:, 14] = True  # the pole
    out = surface_above(lab, surface, np.zeros((h, w), bool), SkyMaskConfig())
    assert out[:10, 3:6].all()  # above the wall's inner columns, up to the top
    assert not out[:, 14].any() and not out[:, 10:].any()


def test_pixels_take_the_label_of_the_nearer_colour_the_lidar_sampled():
    """Rows 0..9 a bluish dark sky whose row 3 the beams missed; rows 10..19 a neutral dark wall they hit
    (rows 14..19). Every sky pixel looks like the misses, no wall pixel does; without misses none does."""
    lab = np.zeros((20, 24, 3), np.float32)
    lab[:10] = (15.0, 3.0, -10.0)
    lab[10:] = (18.0, 0.0, 3.0)
    miss = np.zeros((20, 24), bool)
    miss[3] = True
    surface = np.zeros((20, 24), bool)
    surface[14:] = True
    local = measure.normalised_blur(lab, surface, 6.0)
    out = like_misses(lab, local, miss, 6.0)
    assert out[:10].all() and not out[10:].any()
    assert not like_misses(lab, local, np.zeros_like(miss), 6.0).any()


def test_hit_grid_counts_returns_per_working_pixel_by_hand():
    # a 40 x 20 image at a 10 x 5 working size: working pixel (col, row) = (floor(u / 4), floor(v / 4))
    pixels = np.array(
        [
            [0.0, 0.0],  # (0, 0)
            [3.9, 3.9],  # (0, 0) again
            [4.0, 0.0],  # (1, 0)
            [39.99, 19.99],  # (9, 4), the last pixel
            [40.0, 5.0],  # outside: u == W
            [-0.01, 5.0],  # outside
            [12.5, 20.0],  # outside: v == H
        ],
        np.float32,
    )
    grid = hit_grid(pixels, 20, 40, 5, 10)
    want = np.zeros((5, 10), np.int32)
    want[0, 0], want[0, 1], want[4, 9] = 2, 1, 1
    np.testing.assert_array_equal(grid, want)
    assert grid.dtype == np.int32
    assert hit_grid(None, 20, 40, 5, 10) is None
    np.testing.assert_array_equal(hit_grid(np.zeros((0, 2)), 20, 40, 5, 10), np.zeros((5, 10), np.int32))


def test_bluer_than_the_surface_by_hand():
    # a surface of b* = +4 on the left half; on the right, columns of b* -5 (blue, 9 below: yes),
    # -0.5 (not blue enough), -3 (blue but 7 below: yes with margin 4, no with margin 8) and +2
    h, w = 12, 40
    lab = np.zeros((h, w, 3), np.float32)
    lab[..., 0] = 15.0
    lab[:, :20, 2] = 4.0
    for cols, b in ((slice(20, 25), -5.0), (slice(25, 30), -0.5), (slice(30, 35), -3.0), (slice(35, 40), 2.0)):
        lab[:, cols, 2] = b
    surface = np.zeros((h, w), bool)
    surface[:, :20] = True
    local = measure.normalised_blur(lab, surface, 6.0)[0]
    out = region.bluer_than_surface(lab, local, blue_b=-1.0, margin=4.0)
    # the surface's local b* is +4 (its weighted mean, near enough for the weight to count): exact thresholds
    np.testing.assert_array_equal(out[:, 20:25], True)
    np.testing.assert_array_equal(out[:, 25:30], False)
    np.testing.assert_array_equal(out[:, 30:35], True)
    assert not out[:, 35:].any() and not out[:, :20].any()
    strict = region.bluer_than_surface(lab, local, blue_b=-1.0, margin=8.0)
    assert strict[:, 20:25].all() and not strict[:, 25:].any()


def test_hit_grid_numba_and_numpy_alike():
    """The loop against its numpy twin: pixels inside, on the borders, outside and not finite, float32
    and float64, at a working size that does not divide the image's."""
    from tacocc_prep import sky_kernels
    from tacocc_prep.sky_regions import hit_grid_numpy

    rng = np.random.default_rng(9)
    for dtype in (np.float32, np.float64):
        pixels = rng.uniform((-5, -5), (260, 150), (20000, 2)).astype(dtype)
        pixels[:100] = np.round(pixels[:100])  # on pixel and cell borders
        pixels[100:110, 0] = 256.0  # u == W: outside
        pixels[110:120, 1] = np.nextafter(np.float32(144), 0)  # just inside the last row
        pixels[120:130] = np.nan
        want = hit_grid_numpy(pixels, 144, 256, 90, 160)
        got = sky_kernels.hit_counts(pixels, 144, 256, 90, 160)
        assert got.dtype == np.int32 and got.shape == (90, 160) and want.sum() > 15000
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(sky_kernels.hit_counts(np.zeros((0, 2)), 20, 40, 5, 10), np.zeros((5, 10), np.int32))
