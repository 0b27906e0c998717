"""tacocc_prep.lidar.voxelize: hand-counted voxels with and without the cap, a loop reference, its compiled
loops, and the lidar branch's dynamic voxelization bit for bit (named apart from
tests/tacocc/ops/test_voxelize.py: test modules share one namespace)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tacocc.grid import GridSpec
from tacocc.ops.voxelize import dynamic_voxelize
from tacocc.presets import PRESETS
from tacocc_prep.lidar import (
    aggregate_sweeps,
    voxelize,
)
from tacocc_prep.lidar import compiled as numba_switch
from tacocc_prep.lidar.voxelize import _voxels, voxel_features, voxel_keys, voxel_means


@pytest.mark.usefixtures("kernels")
def test_voxelize_hand_counted_with_the_cap():
    grid = GridSpec((0.0, 0.0, 0.0, 4.0, 4.0, 2.0), (1.0, 1.0, 1.0))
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
    vox = voxelize(pts, grid, 3)
    assert vox.grid.shape == (4, 4, 2)
    np.testing.assert_array_equal(vox.coords, [[0, 0, 0], [1, 2, 1], [3, 3, 1]])  # ordered by (x, y, z)
    assert vox.coords.dtype == np.int32
    np.testing.assert_array_equal(vox.counts, [2, 3, 1])
    np.testing.assert_array_equal(vox.num_points, [2, 5, 1])
    # the means, the offsets of the mean x, y, z from the voxel centre (0.5, 2.5, 1.5 m, ...), the count
    np.testing.assert_allclose(
        vox.features,
        [
            [0.3, 0.4, 0.5, 2.0, 0.25, -0.2, -0.1, 0.0, 2],
            [1.5, 2.5, 1.5, 20.0, 0.05, 0.0, 0.0, 0.0, 3],
            [3.99, 3.99, 1.99, 7.0, 0.2, 0.49, 0.49, 0.49, 1],
        ],
        rtol=1e-6,
        atol=1e-6,
    )
    # Reversed, the capped voxel averages its last 3 points instead; the others do not change.
    rev = voxelize(pts[::-1], grid, 3)
    np.testing.assert_array_equal(rev.coords, vox.coords)
    np.testing.assert_allclose(rev.features[1, :5], [4.4 / 3, 7.4 / 3, 4.4 / 3, 410.0, 0.95 / 3], rtol=1e-6)
    np.testing.assert_allclose(rev.features[[0, 2]], vox.features[[0, 2]], rtol=1e-6)
    # Without the cap, voxel (1, 2, 1) averages all five points (x: 1.5 + 1.1 + 1.9 + 1.2 + 1.3 = 7.0)
    every = voxelize(pts, grid)
    np.testing.assert_array_equal(every.counts, [2, 5, 1])
    np.testing.assert_allclose(every.features[1], [1.4, 2.4, 1.4, 252.0, 0.2, -0.1, -0.1, -0.1, 5], rtol=1e-6)
    empty = voxelize(np.zeros((0, 5), np.float32), grid)
    assert empty.coords.shape == (0, 3) and empty.features.shape == (0, 9)
    with pytest.raises(ValueError, match="max_points"):
        voxelize(pts, grid, 0)


def _random_cloud(seed: int, n: int = 60_000) -> np.ndarray:
    """Points over and beyond the tiny grid, dense near the car (hundreds per voxel), some on the voxel
    bounds and the grid's edges, some not finite."""
    rng = np.random.default_rng(seed)
    pts = (rng.random((n, 5)) * [110, 110, 10, 255, 0.5] - [55, 55, 6, 0, 0]).astype(np.float32)
    near = n // 4
    pts[:near, :3] = (rng.normal(size=(near, 3)) * [0.5, 0.5, 0.2]).astype(np.float32)
    pts[near : near + 500, 0] = np.round(pts[near : near + 500, 0] * 4) / 4  # on x bounds of 0.25 m voxels
    pts[near + 500 : near + 510, :3] = [[-50.0, -50.0, -5.0]] * 5 + [[50.0, 0.0, 0.0]] * 5  # first voxel; outside
    pts[near + 510 : near + 520, 2] = np.nan
    return pts[rng.permutation(n)]


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("compiled", [True, False])
def test_voxelize_equals_dynamic_voxelize_bit_for_bit(compiled):
    """Without a cap, prep's voxels are the lidar branch's input: the same voxels in the same order and the
    same float32 features (means, offsets, counts), on every preset's grid."""
    for seed, name in enumerate(("tiny", "paper", "occ3d")):
        grid = PRESETS[name].lidar_grid
        pts = _random_cloud(seed)
        vox = voxelize(pts, grid, compiled=compiled)
        coords, feats, _ = dynamic_voxelize([torch.from_numpy(pts)], grid)
        assert len(vox.coords) > 1000 and vox.counts.max() > 20  # dense voxels: long sums
        np.testing.assert_array_equal(vox.coords, coords[:, 1:].numpy(), err_msg=name)
        np.testing.assert_array_equal(vox.features, feats.numpy(), err_msg=name)  # every bit
    grid = PRESETS["tiny"].lidar_grid
    # a voxel at the grid's lower corner holds the 5 points there; the 5 at x = 50 m are outside
    vox = voxelize(_random_cloud(0), grid, compiled=compiled)
    assert vox.counts[0] >= 5 and tuple(vox.coords[0]) == (0, 0, 0)


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("cap", [1, 7])
def test_voxelize_compiled_and_numpy_alike_with_a_cap(cap):
    # points outside the grid and not finite among them (so the rows kept are not 0..N-1), dense voxels
    # well over the cap: each voxel's first `cap` points in input order, the same bits on both paths
    grid = PRESETS["tiny"].lidar_grid
    pts = _random_cloud(5)
    fast, slow = voxelize(pts, grid, cap, compiled=True), voxelize(pts, grid, cap, compiled=False)
    assert fast.num_points.max() > 10 * cap and fast.counts.max() == cap
    for field in ("coords", "counts", "num_points", "features"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(slow, field), err_msg=field)


@pytest.mark.usefixtures("kernels")
def test_voxelize_matches_a_loop_on_the_synthetic_world(nusc, keyframe_tokens):
    agg = aggregate_sweeps(nusc, keyframe_tokens[1])
    pts = agg.points[::7]
    grid = GridSpec((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.5, 0.5, 0.5))
    vox = voxelize(pts, grid, 4)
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
        np.testing.assert_allclose(f[:5], chosen.mean(axis=0), rtol=1e-5, atol=1e-5)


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
    uk, counts, num, feats = voxel_means(sk, order, np.arange(len(pts)), pts, 3)
    np.testing.assert_array_equal(uk, [0, 1])
    np.testing.assert_array_equal(counts, [3, 1])
    np.testing.assert_array_equal(num, [4, 1])
    np.testing.assert_array_equal(feats, [[2.0, 0.0], [10.0, 1.0]])
    assert feats.dtype == np.float64  # rounded to float32 once, after the offsets (as dynamic_voxelize)


def test_voxel_features_by_hand_and_as_the_whole_array_steps():
    # grid 4 x 3 x 2 voxels of (0.5, 1, 2) m from (-1, 0, -2): key 17 is index (2, 2, 1), centre
    # (-1 + 2.5 * 0.5, 0 + 2.5 * 1, -2 + 1.5 * 2) = (0.25, 2.5, 1.0)
    grid = GridSpec((-1.0, 0.0, -2.0, 1.0, 3.0, 2.0), (0.5, 1.0, 2.0))
    keys, counts = np.array([1, 17]), np.array([2, 5])
    means = np.array([[-0.9, 0.4, -1.0, 7.0], [0.3, 2.0, 1.5, 0.25]])
    coords, feats = voxel_features(keys, counts, means, grid.lower, grid.size, grid.shape)
    np.testing.assert_array_equal(coords, [[0, 0, 1], [2, 2, 1]])
    np.testing.assert_allclose(feats[1], [0.3, 2.0, 1.5, 0.25, 0.05, -0.5, 0.5, 5.0], rtol=0, atol=1e-6)
    assert coords.dtype == np.int32 and feats.dtype == np.float32
    # and bit for bit what the whole-array steps give, on many voxels of a realistic grid
    rng = np.random.default_rng(3)
    grid = PRESETS["tiny"].lidar_grid
    keys = np.unique(rng.integers(0, int(np.prod(grid.shape)), 5000))
    counts = rng.integers(1, 40, len(keys))
    means = rng.normal(0, 20, (len(keys), 5))
    ref = _voxels(keys, counts, counts, means, grid)
    coords, feats = voxel_features(keys, counts, means, grid.lower, grid.size, grid.shape)
    np.testing.assert_array_equal(coords, ref.coords)
    np.testing.assert_array_equal(feats, ref.features)
