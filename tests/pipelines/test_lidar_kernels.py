"""tacocc_prep.lidar_kernels: each compiled loop against its numpy twin or a plain reference.

tests/pipelines/test_lidar.py runs the denoise and voxelize tests on both implementations (its
``kernels`` fixture); here the kernels themselves, and both paths on the synthetic world's clouds.
"""

from __future__ import annotations

import numpy as np
import pytest

from tacocc_prep import lidar_kernels
from tacocc_prep.lidar import LidarConfig, aggregate_sweeps, denoise, voxelize
from tacocc_prep.lidar_denoise import denoise_points, sorted_order


def test_numba_imports():
    assert lidar_kernels.AVAILABLE  # a dependency of the prep extra: without it these tests fail, not skip


def test_kernels_compile_without_a_writable_cache(monkeypatch):
    # numba raises at decoration when no cache folder is writable (a read-only install, no home): the
    # kernels then compile without caching instead of breaking the import
    import numba

    real = numba.njit

    def njit(*args, **kwargs):
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function 'f': no locator available for file 'x.py'")
        return real(*args, **kwargs)

    monkeypatch.setattr(numba, "njit", njit)

    def double(a):
        return a * 2

    assert lidar_kernels._jit(double)(21) == 42


@pytest.mark.parametrize(
    "n, top", [(1000, 50), (1000, 2**36), (300_000, 2**36), (1000, 2**53), (1000, 2**62), (2, 1), (1, 7), (0, 1)]
)
def test_radix_sort_is_the_stable_argsort(n, top):
    # 2**53 and 2**62 with 1000 rows leave no room for the row index in the key: the two-array path
    rng = np.random.default_rng(n + top)
    keys = rng.integers(0, top, n)
    order, sorted_keys = lidar_kernels.radix_sorted_order(keys)
    np.testing.assert_array_equal(order, np.argsort(keys, kind="stable"))
    np.testing.assert_array_equal(sorted_keys, np.sort(keys))


def test_radix_sort_keeps_ties_in_input_order_and_skips_shared_digits():
    keys = np.array([5, 3, 5, 5, 0, 3, 1 << 40, 5])  # every low digit of 1 << 40 is shared with 0
    order, sorted_keys = lidar_kernels.radix_sorted_order(keys)
    np.testing.assert_array_equal(order, [4, 1, 5, 0, 2, 3, 7, 6])
    np.testing.assert_array_equal(sorted_keys, [0, 3, 3, 5, 5, 5, 5, 1 << 40])
    same = np.full(10, 9)
    np.testing.assert_array_equal(lidar_kernels.radix_sorted_order(same)[0], np.arange(10))
    with pytest.raises(ValueError, match="non-negative"):
        lidar_kernels.radix_sorted_order(np.array([1, -1]))


def test_sorted_order_gives_the_same_answer_either_way():
    keys = np.random.default_rng(2).integers(0, 2**30, 5000)
    for a, b in zip(sorted_order(keys, compiled=True), sorted_order(keys, compiled=False)):
        np.testing.assert_array_equal(a, b)


def test_fast_atan2_is_within_2e7_rad_of_numpy_everywhere():
    # every octant and its borders, the axes, both zeros, tiny and huge magnitudes
    angle = np.linspace(-np.pi, np.pi, 200_001)
    radius = np.geomspace(1e-6, 1e4, 7)
    y = (np.sin(angle)[:, None] * radius).ravel()
    x = (np.cos(angle)[:, None] * radius).ravel()
    specials = np.array(
        [
            (0.0, 1.0),
            (0.0, -1.0),
            (1.0, 0.0),
            (-1.0, 0.0),
            (1.0, 1.0),
            (-1.0, -1.0),
            (1.0, -1.0),
            (-1.0, 1.0),
            (1e-30, -1.0),
            (-1e-30, -1.0),
            (0.0, 0.0),
            (2.0, 3.0),
        ]
    )
    y, x = np.r_[y, specials[:, 0]], np.r_[x, specials[:, 1]]
    got = np.array([lidar_kernels.fast_atan2(a, b) for a, b in zip(y[::97], x[::97])])
    want = np.arctan2(y[::97], x[::97])
    assert np.abs(got - want).max() < 2e-7
    got_all = lidar_kernels._spherical_keys(x, y, np.zeros_like(x), np.hypot(x, y), 0.02, np.log(0.5), 0.5, 159, 20)[2]
    err = np.abs(got_all - np.arctan2(y, x))
    assert err.max() < 2e-7, f"worst at ({y[err.argmax()]}, {x[err.argmax()]})"
    assert got_all.min() >= -np.pi and got_all.max() <= np.pi


@pytest.mark.parametrize("scale", [1.0, 255.0])
def test_sweep_into_equals_the_numpy_transform(scale):
    from tacocc.geometry import make_transform
    from tacocc_prep.lidar import _transform_into

    rng = np.random.default_rng(7)
    raw = (rng.normal(0, 30, (5000, 5)) * [1, 1, 0.1, 0.01, 1]).astype(np.float32)
    turn = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T = make_transform(turn * np.sign(np.linalg.det(turn)), rng.normal(0, 5, 3))
    got = np.empty_like(raw)
    lidar_kernels.sweep_into(T, raw, got, scale, 0.35)
    want = np.empty_like(raw)
    _transform_into(T, raw, want)
    want[:, 3] = raw[:, 3] if scale == 1.0 else raw[:, 3] * np.float32(scale)
    want[:, 4] = 0.35
    np.testing.assert_array_equal(got, want)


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
    keys, rows = lidar_kernels.voxel_keys(pts, np.zeros(3), np.full(3, 2.0), np.ones(3), (2, 2, 2))
    # x-major: (0, 0, 0) -> 0, (1, 0, 1) -> 5, (1, 1, 1) -> 7; the points at 2.0, -0.1 and NaN are outside
    np.testing.assert_array_equal(keys, [0, 5, 7])
    np.testing.assert_array_equal(rows, [0, 1, 5])
    # a float64 coordinate a hair below the upper bound whose index rounds up to the grid's size (360.0
    # here) lands in the last voxel, as GridSpec.world_to_index's clip puts it
    lower, upper = np.array([-34.6, 0, 0]), np.array([1.3999999999999986, 1, 1])
    edge = np.array([[np.nextafter(upper[0], 0), 0.5, 0.5]])
    assert (edge[0, 0] - lower[0]) / 0.1 == 360.0
    keys, _ = lidar_kernels.voxel_keys(edge, lower, upper, np.array([0.1, 1, 1]), (360, 1, 1))
    np.testing.assert_array_equal(keys, [359])


def test_voxel_means_sum_the_first_points_in_input_order():
    pts = np.array([[1, 0], [2, 0], [3, 0], [10, 1], [4, 0]], np.float64)
    keys = np.array([0, 0, 0, 1, 0])
    order, sk = lidar_kernels.radix_sorted_order(keys)
    uk, counts, num, feats = lidar_kernels.voxel_means(sk, order, pts, 3)
    np.testing.assert_array_equal(uk, [0, 1])
    np.testing.assert_array_equal(counts, [3, 1])
    np.testing.assert_array_equal(num, [4, 1])
    np.testing.assert_array_equal(feats, [[2.0, 0.0], [10.0, 1.0]])
    assert feats.dtype == np.float32


def test_both_paths_decide_alike_on_the_synthetic_world(nusc, keyframe_tokens):
    # whole keyframes of 10 sweeps: every reason, bit for bit; and the voxels of what is kept
    for token in keyframe_tokens[::5]:
        agg = aggregate_sweeps(nusc, token)
        fast, slow = denoise(agg, compiled=True), denoise(agg, compiled=False)
        assert fast.counts["outlier"] > 100 and fast.counts["out_of_range"] > 0
        np.testing.assert_array_equal(fast.reason, slow.reason)
        pts = agg.points[fast.keep]
        a, b = voxelize(pts, compiled=True), voxelize(pts, compiled=False)
        for name in ("coords", "counts", "num_points", "features"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_both_paths_alike_on_float64_points_out_of_order_with_non_finite_ones(nusc, keyframe_tokens):
    # the kernels are compiled per dtype and layout: float64, a strided column view, shuffled files
    agg = aggregate_sweeps(nusc, keyframe_tokens[3])
    rng = np.random.default_rng(4)
    pts = agg.points.astype(np.float64)
    pts[rng.choice(len(pts), 50, replace=False), rng.integers(0, 3, 50)] = np.nan
    perm = rng.permutation(len(pts))
    wide = np.concatenate([pts[perm], np.ones((len(pts), 1))], axis=1)[:, :5]  # not C-contiguous rows
    cfg = LidarConfig()
    kwargs = dict(
        lidar_to_ego=agg.lidar_to_ego, sweep_to_keyframe=agg.sweep_to_keyframe, source_file=agg.source_file[perm]
    )
    fast = denoise_points(wide, cfg, compiled=True, **kwargs)
    slow = denoise_points(wide, cfg, compiled=False, **kwargs)
    assert fast.counts["non_finite"] == 50
    np.testing.assert_array_equal(fast.reason, slow.reason)
    a, b = voxelize(wide, cfg, compiled=True), voxelize(wide, cfg, compiled=False)
    for name in ("coords", "counts", "num_points", "features"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
