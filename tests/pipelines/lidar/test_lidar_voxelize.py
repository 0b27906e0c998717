"""tacocc_prep.lidar.voxelize: hand-counted voxels with the cap, a loop reference, and its compiled
loops (named apart from tests/tacocc/ops/test_voxelize.py: test modules share one namespace)."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc_prep.lidar import (
    LidarConfig,
    aggregate_sweeps,
    voxelize,
)
from tacocc_prep.lidar import compiled as numba_switch
from tacocc_prep.lidar.voxelize import voxel_keys, voxel_means


@pytest.mark.usefixtures("kernels")
def test_voxelize_hand_counted_with_the_cap():
    cfg = LidarConfig(pc_range=(0.0, 0.0, 0.0, 4.0, 4.0, 2.0), voxel_size=(1.0, 1.0, 1.0), max_points_per_voxel=3)
    pts = np.array(
        [
            [1.5, 2.5, 1.5, 10, 0.0],  # voxel (1, 2, 1): 5 points, the first 3 count
            [0.2, 0.2, 0.2, 1, 0.0],  # voxel (0, 0, 0): 2 points
            [1.1, 2.1, 1.1, 20, 0.05],
            [9.0, 0.5, 0.5, 99, 0.0],  # outside
            [1.9, 2.9, 1.9, 30, 0.1],
            [0.4, 0.6, 0.8, 3, 0.5],
            [1.2, 2.2, 1.2, 500, 0.4],  # 4th and 5th of voxel (1, 2, 1): beyond the cap
            [np.nan, 1.0, 1.0, 0, 0],
            [1.3, 2.3, 1.3, 700, 0.45],
            [3.99, 3.99, 1.99, 7, 0.2],  # voxel (3, 3, 1)
        ],
        dtype=np.float32,
    )
    vox = voxelize(pts, cfg)
    assert vox.grid.shape == (4, 4, 2)
    np.testing.assert_array_equal(vox.coords, [[0, 0, 0], [1, 2, 1], [3, 3, 1]])  # ordered by (x, y, z)
    assert vox.coords.dtype == np.int32
    np.testing.assert_array_equal(vox.counts, [2, 3, 1])
    np.testing.assert_array_equal(vox.num_points, [2, 5, 1])
    np.testing.assert_allclose(
        vox.features,
        [
            [0.3, 0.4, 0.5, 2.0, 0.25],
            [1.5, 2.5, 1.5, 20.0, 0.05],
            [3.99, 3.99, 1.99, 7.0, 0.2],
        ],
        rtol=1e-6,
    )
    np.testing.assert_array_equal(voxelize(pts, cfg).features, vox.features)
    # Reversed, the capped voxel averages its last 3 points instead; the others do not change.
    rev = voxelize(pts[::-1], cfg)
    np.testing.assert_array_equal(rev.coords, vox.coords)
    np.testing.assert_allclose(rev.features[1], [4.4 / 3, 7.4 / 3, 4.4 / 3, 410.0, 0.95 / 3], rtol=1e-6)
    np.testing.assert_allclose(rev.features[[0, 2]], vox.features[[0, 2]], rtol=1e-6)
    empty = voxelize(np.zeros((0, 5), np.float32), cfg)
    assert empty.coords.shape == (0, 3) and empty.features.shape == (0, 5)


@pytest.mark.usefixtures("kernels")
def test_voxelize_matches_a_loop_on_the_synthetic_world(nusc, keyframe_tokens):
    agg = aggregate_sweeps(nusc, keyframe_tokens[1])
    pts = agg.points[::7]
    cfg = LidarConfig(voxel_size=(0.5, 0.5, 0.5), max_points_per_voxel=4)
    vox = voxelize(pts, cfg)
    grid = cfg.lidar_grid
    first = {}
    for p in pts:  # the slow reference: first max_points per voxel in input order
        if not grid.contains_points(p[None])[0]:
            continue
        key = tuple(grid.world_to_index(p[None])[0])
        first.setdefault(key, []).append(p)
    assert len(first) == len(vox.coords)
    for c, n, f in zip(vox.coords[::50], vox.counts[::50], vox.features[::50]):
        chosen = np.array(first[tuple(c)][:4], dtype=np.float64)
        assert n == len(chosen)
        np.testing.assert_allclose(f, chosen.mean(axis=0), rtol=1e-5, atol=1e-5)


def test_voxel_keys_by_hand():
    pts = np.array(
        [
            [0.5, 0.5, 0.5],
            [1.5, 0.2, 1.9],
            [2.0, 0.0, 0.0],
            [-0.1, 0.0, 0.0],
            [np.nan, 0, 0],
            [1.999999, 1.999999, 1.999999],
        ],
        np.float32,
    )
    keys, rows = voxel_keys(pts, np.zeros(3), np.full(3, 2.0), np.ones(3), (2, 2, 2))
    # x-major: (0, 0, 0) -> 0, (1, 0, 1) -> 5, (1, 1, 1) -> 7; the points at 2.0, -0.1 and NaN are outside
    np.testing.assert_array_equal(keys, [0, 5, 7])
    np.testing.assert_array_equal(rows, [0, 1, 5])
    # a float64 coordinate a hair below the upper bound whose index rounds up to the grid's size (360.0
    # here) lands in the last voxel, as GridSpec.world_to_index's clip puts it
    lower, upper = np.array([-34.6, 0, 0]), np.array([1.3999999999999986, 1, 1])
    edge = np.array([[np.nextafter(upper[0], 0), 0.5, 0.5]])
    assert (edge[0, 0] - lower[0]) / 0.1 == 360.0
    keys, _ = voxel_keys(edge, lower, upper, np.array([0.1, 1, 1]), (360, 1, 1))
    np.testing.assert_array_equal(keys, [359])


def test_voxel_means_sum_the_first_points_in_input_order():
    pts = np.array([[1, 0], [2, 0], [3, 0], [10, 1], [4, 0]], np.float64)
    keys = np.array([0, 0, 0, 1, 0])
    order, sk = numba_switch.radix_sorted_order(keys)
    uk, counts, num, feats = voxel_means(sk, order, pts, 3)
    np.testing.assert_array_equal(uk, [0, 1])
    np.testing.assert_array_equal(counts, [3, 1])
    np.testing.assert_array_equal(num, [4, 1])
    np.testing.assert_array_equal(feats, [[2.0, 0.0], [10.0, 1.0]])
    assert feats.dtype == np.float32
