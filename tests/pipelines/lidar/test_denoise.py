"""tacocc_prep.lidar.denoise: the outlier search against brute-force counts, both searches and both
paths, and the denoiser on the synthetic world."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from lidar_testdata import CODE, FAR_EGO, LIDAR_TO_EGO, NO_OUTLIERS, cloud, truth_flags

from tacocc.grid import GridSpec
from tacocc.presets import PRESETS
from tacocc_prep.lidar import (
    OUTLIER_SEARCHES,
    LidarConfig,
    aggregate_sweeps,
    denoise,
    denoise_points,
    voxelize,
)
from tacocc_prep.lidar.denoise import isolated_spherical


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("search", OUTLIER_SEARCHES)
def test_outlier_radius_grows_with_range_and_counts_other_points(search):
    cfg = LidarConfig(outlier_min_neighbors=1, outlier_radius=0.03, outlier_radius_per_m=0.02, outlier_search=search)
    # Pairs 0.3 m apart: r(5 m) = 0.1 m (isolated), r(40 m) = 0.8 m (not). A triple 0.04 m apart at 5 m.
    xyz = np.array([(0, 5, 0), (0.3, 5, 0), (0, 40, 0), (0.3, 40, 0), (5, 0, 0), (5, 0.04, 0), (5, 0.08, 0)])
    res = denoise_points(cloud(xyz), cfg, lidar_to_ego=FAR_EGO)
    np.testing.assert_array_equal(res.reason, [CODE["outlier"]] * 2 + [0] * 5)
    cfg2 = LidarConfig(outlier_min_neighbors=2, outlier_radius=0.03, outlier_radius_per_m=0.02, outlier_search=search)
    res2 = denoise_points(cloud(xyz), cfg2, lidar_to_ego=FAR_EGO)
    # with k = 2 the pairs go (one other each); each point of the triple has 2 others within 0.1 m
    np.testing.assert_array_equal(res2.reason, [CODE["outlier"]] * 4 + [0] * 3)
    # a lone point has no neighbour at all; no points, no decisions
    np.testing.assert_array_equal(
        denoise_points(cloud([(5, 5, 0)]), cfg, lidar_to_ego=FAR_EGO).reason, [CODE["outlier"]]
    )
    assert denoise_points(np.zeros((0, 5), np.float32), cfg, lidar_to_ego=FAR_EGO).keep.shape == (0,)


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("search", OUTLIER_SEARCHES)
def test_outliers_count_neighbours_just_outside_the_grid(search):
    # r(14.1 m) = 0.25 m. Inside the top of the range (z < 3 m), a point whose two neighbours lie just above
    # it is kept; the same trio with the neighbours 2 m above the range leaves it isolated. The outside
    # points themselves are out_of_range, never outliers.
    cfg = LidarConfig(outlier_search=search, outlier_min_neighbors=2, outlier_radius=0.03, outlier_radius_per_m=0.018)
    trio = [(10.0, 10.0, 2.95), (10.0, 10.05, 3.05), (10.05, 10.0, 3.1)]
    lifted = [(-10.0, 10.0, 2.95), (-10.0, 10.05, 5.05), (-10.05, 10.0, 5.1)]
    res = denoise_points(cloud(trio + lifted), cfg, lidar_to_ego=FAR_EGO)
    oor = CODE["out_of_range"]
    np.testing.assert_array_equal(res.reason, [0, oor, oor, CODE["outlier"], oor, oor])


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("search", OUTLIER_SEARCHES)
def test_outlier_decisions_match_a_brute_force_count(search):
    rng = np.random.default_rng(3)
    # dense clumps (the crowded-cell shortcut), sparse far points and uniform clutter
    clumps = rng.normal(0, 0.02, (600, 3)) + rng.uniform(-8, 8, (600, 3)).round(0)
    far = rng.uniform(-45, 45, (500, 3)) * [1, 1, 0.05]
    clutter = rng.uniform(-20, 20, (400, 3)) * [1, 1, 0.1]
    xyz = np.concatenate([clumps, far, clutter])
    cfg = LidarConfig(
        outlier_min_neighbors=2, outlier_radius=0.05, outlier_radius_per_m=0.03, min_range=0.0, outlier_search=search
    )
    res = denoise_points(cloud(xyz), cfg, lidar_to_ego=FAR_EGO)
    inside = res.reason != CODE["out_of_range"]
    pts = cloud(xyz)[:, :3].astype(np.float64)
    d = np.linalg.norm(pts, axis=1)
    r = np.maximum(0.05, 0.03 * d)
    pair = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    others = (pair <= r[:, None]).sum(axis=1) - 1
    expected = inside & (others < 2)
    assert 50 < expected.sum() < len(xyz) - 50
    np.testing.assert_array_equal(res.reason == CODE["outlier"], expected)


def _brute_force_isolated(xyz: np.ndarray, k: int, r0: float, per_m: float) -> np.ndarray:
    pts = np.asarray(xyz, dtype=np.float64)
    r = np.maximum(r0, per_m * np.linalg.norm(pts, axis=1))
    pair = ((pts[:, None] - pts[None]) ** 2).sum(axis=2)
    return (pair <= (r * r)[:, None]).sum(axis=1) - 1 < k


def _hard_geometry(rng) -> np.ndarray:
    """Clouds where the spherical search's bounds are stretched: at the poles, around the sensor, across
    the azimuth seam, far and sparse, plus surfaces the window pass settles."""
    return np.concatenate(
        [
            rng.normal(0, 1, (250, 3)) * [0.05, 0.05, 1.0] + [0, 0, 4.0],  # along the axis above the sensor: most
            rng.normal(0, 1, (250, 3)) * [0.05, 0.05, 0.5] + [0, 0, -3.0],  # neighbourhoods hold a pole; and below
            rng.normal(0, 0.12, (250, 3)),  # around the sensor: d < r(d) and d below the first range row
            rng.normal(0, 0.9, (250, 3)) + [-20, 0, 0],  # azimuth +-pi: the intervals wrap
            rng.normal(0, 0.06, (150, 3)) + [15, 15, -1.5],
            rng.uniform(-60, 60, (300, 3)) * [1, 1, 0.08],  # far and sparse: radii up to ~1.5 m
            np.c_[rng.uniform(-10, 10, 300), rng.uniform(-10, 10, 300), np.full(300, -1.8)],  # a ground plane
        ]
    )


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("k", [1, 2, 4])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("row_step, window", [(0.02, 3), (0.005, 8), (0.3, 1), (0.02, 0)])
def test_spherical_search_equals_a_brute_force_count_where_the_geometry_is_hard(k, dtype, row_step, window):
    # The speed knobs (row step, window; 0 sends every point to the full search) must not change a decision.
    rng = np.random.default_rng(5)
    xyz = _hard_geometry(rng).astype(dtype)
    cfg = LidarConfig(outlier_min_neighbors=k, outlier_radius=0.05, outlier_radius_per_m=0.025)
    decide = rng.random(len(xyz)) < 0.8
    dist = np.linalg.norm(xyz.astype(np.float64), axis=1)
    got = isolated_spherical(*(xyz[:, a] for a in range(3)), dist, decide, cfg, row_step=row_step, window=window)
    expected = decide & _brute_force_isolated(xyz, k, 0.05, 0.025)
    assert 100 < expected.sum() < decide.sum() - 100
    for region in (slice(0, 500), slice(500, 750), slice(750, 1000)):  # the poles, the sensor, the seam
        assert 0 < expected[region].sum() < decide[region].sum()
    np.testing.assert_array_equal(got, expected)


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("window", [0, 3])
def test_spherical_search_at_a_radius_exactly_met_and_just_missed(dtype, window):
    # A fixed radius of 0.5 m (no growth with range) and three points in a row: "within r" includes r
    # itself, so 0.5 m apart the ends have one neighbour; 0.05 mm farther they have none.
    cfg = LidarConfig(outlier_min_neighbors=1, outlier_radius=0.5, outlier_radius_per_m=0.0)
    for gap, expected in ((0.5, [False, False, False]), (0.50005, [True, True, True])):
        xyz = np.array([[10.0, 0.0, 0.0], [10.0, gap, 0.0], [10.0, 2 * gap, 0.0]]).astype(dtype)
        dist = np.linalg.norm(xyz.astype(np.float64), axis=1)
        got = isolated_spherical(xyz[:, 0], xyz[:, 1], xyz[:, 2], dist, np.ones(3, bool), cfg, window=window)
        np.testing.assert_array_equal(got, expected)


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("window", [0, 3])
def test_spherical_search_counts_each_point_with_its_own_radius(window):
    # r(d) = 0.5 d: 0.6 m apart, the point at 1.6 m (r 0.8 m) has the one at 1 m (r 0.5 m); not the reverse.
    cfg = LidarConfig(outlier_min_neighbors=1, outlier_radius=0.01, outlier_radius_per_m=0.5)
    xyz = np.array([[1.0, 0.0, 0.0], [1.6, 0.0, 0.0]], np.float32)
    dist, decide = np.array([1.0, 1.6]), np.ones(2, bool)
    got = isolated_spherical(xyz[:, 0], xyz[:, 1], xyz[:, 2], dist, decide, cfg, window=window)
    np.testing.assert_array_equal(got, [True, False])


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("flip", [False, True])
def test_window_pass_counts_each_point_of_a_pair_with_its_own_radius(flip):
    # Two points in the same range row (ln d within one 0.02 step), one lower so it sorts first. With
    # r(d) = 0.5 d they are 0.4985 m apart: inside the radius of the farther one (d 1.0065 m), outside
    # the nearer one's (d 0.987 m). The window pass compares them; only the farther one has a neighbour.
    cfg = LidarConfig(outlier_min_neighbors=1, outlier_radius=0.01, outlier_radius_per_m=0.5)
    d_near, d_far, gap = 0.987, 1.0065, 0.4985
    turn = np.arccos((d_near**2 + d_far**2 - gap**2) / (2 * d_near * d_far))
    el_near, el_far = (0.3, 0.3 - turn) if not flip else (0.3 - turn, 0.3)  # which one sorts first
    xyz = np.array(
        [
            [d_near * np.cos(el_near), 0.0, d_near * np.sin(el_near)],
            [d_far * np.cos(el_far), 0.0, d_far * np.sin(el_far)],
            [30.0, 0.0, 0.0],
        ],
        np.float32,
    )
    dist = np.linalg.norm(xyz.astype(np.float64), axis=1)
    apart = np.linalg.norm(xyz[0].astype(np.float64) - xyz[1])
    assert 0.5 * dist[0] < apart <= 0.5 * dist[1]
    got = isolated_spherical(xyz[:, 0], xyz[:, 1], xyz[:, 2], dist, np.ones(3, bool), cfg, row_step=0.02, window=2)
    np.testing.assert_array_equal(got, [True, False, True])


@pytest.mark.usefixtures("kernels")
def test_spherical_search_counts_a_neighbour_once_around_a_pole():
    # Straight above the sensor the neighbourhood holds the pole: the whole azimuth circle is searched,
    # whose ends meet opposite the query; a neighbour there must still count once (k = 2: one is too few).
    cfg = LidarConfig(outlier_min_neighbors=2, outlier_radius=0.05, outlier_radius_per_m=0.025)
    for az in (0.5, 2.0, -1.0, -2.5):
        c, s = 0.01 * np.cos(az), 0.01 * np.sin(az)
        xyz = np.array([[c, s, 4.0], [-c, -s, 4.05], [30.0, 0.0, 0.0]], np.float32)
        dist = np.linalg.norm(xyz.astype(np.float64), axis=1)
        got = isolated_spherical(xyz[:, 0], xyz[:, 1], xyz[:, 2], dist, np.ones(3, bool), cfg, window=0)
        np.testing.assert_array_equal(got, [True, True, True])


def test_searches_agree_and_ignore_point_order_on_the_synthetic_world(nusc, keyframe_tokens):
    rng = np.random.default_rng(0)
    for token in keyframe_tokens[::2]:
        agg = aggregate_sweeps(nusc, token)
        res = denoise(agg)
        ref = denoise(agg, LidarConfig(outlier_search="open3d"))
        assert res.counts["outlier"] > 100
        np.testing.assert_array_equal(res.reason, ref.reason)
        perm = rng.permutation(len(agg.points))
        shuffled = denoise_points(
            agg.points[perm],
            LidarConfig(),
            lidar_to_ego=agg.lidar_to_ego,
            sweep_to_keyframe=agg.sweep_to_keyframe,
            source_file=agg.source_file[perm],
        )
        np.testing.assert_array_equal(shuffled.reason, res.reason[perm])


def test_denoiser_on_the_synthetic_world(nusc, synth_dir, keyframe_tokens):
    noise = removed_noise = real = kept_real = ego = kept_ego = 0
    for token in keyframe_tokens:
        agg = aggregate_sweeps(nusc, token)
        flags = truth_flags(synth_dir, agg)
        res = denoise(agg)
        in_range = np.all((agg.points[:, :3] >= [-50, -50, -5]) & (agg.points[:, :3] < [50, 50, 3]), axis=1)
        assert np.all(res.keep <= in_range)
        noise += int(((flags == 1) & in_range).sum())
        removed_noise += int(((flags == 1) & in_range & ~res.keep).sum())
        real += int(((flags == 0) & in_range).sum())
        kept_real += int(((flags == 0) & res.keep).sum())
        ego += int((flags == 2).sum())
        kept_ego += int(((flags == 2) & res.keep).sum())
        assert not np.any((flags == 0) & np.isin(res.reason, [CODE["ego"], CODE["too_close"]]))
    assert noise > 1000 and ego > 1000
    assert kept_ego == 0
    assert removed_noise / noise >= 0.90, f"noise recall {removed_noise / noise:.3f}"
    assert kept_real / real >= 0.99, f"real kept {kept_real / real:.4f}"


# --- voxelization ---------------------------------------------------------------------------------


@pytest.mark.usefixtures("kernels")
def test_a_sparse_real_return_at_40_m_survives_a_single_sweep():
    """One HDL-32E sweep (1 neighbour within 0.035 d): two returns of one ring 0.33 degrees apart at 40 m
    (0.23 m), and a return whose only neighbour is the next beam's, 1.33 degrees (0.93 m) up, stay
    (r(40 m) = 1.4 m); a lone speck of rain 3 m away goes (r = 0.105 m, nothing within)."""
    cfg = LidarConfig(nsweeps=1)
    az = np.deg2rad([20.0, 20.33])
    ring = [(40 * np.cos(a), 40 * np.sin(a), 0.0) for a in az]
    up = np.deg2rad(1.33)
    beams = [(-40.0, 5.0, 0.0), (-40.0 * np.cos(up), 5.0, 40.0 * np.sin(up))]
    xyz = np.array(ring + beams + [(2.0, 2.2, 0.4)])
    res = denoise_points(cloud(xyz), cfg, lidar_to_ego=FAR_EGO)
    np.testing.assert_array_equal(res.reason, [0, 0, 0, 0, CODE["outlier"]])


def test_surface_returns_are_the_kept_and_those_only_outside_the_grid():
    xyz = [(10.05, 10.05, 0.05), (10.05, 60.0, 0.05), (10.05, 10.05, -5.01), (0.0, 0.6, 0.0), (np.nan, 1.0, 1.0)]
    res = denoise_points(cloud(xyz), replace(NO_OUTLIERS, ghost_margin=100.0), lidar_to_ego=LIDAR_TO_EGO)
    np.testing.assert_array_equal(res.surface_returns, [True, True, True, False, False])
    res = denoise_points(cloud(xyz), NO_OUTLIERS, lidar_to_ego=LIDAR_TO_EGO)  # -5 m at rho 15: a ghost
    np.testing.assert_array_equal(res.surface_returns, [True, True, False, False, False])


def test_both_paths_decide_alike_on_the_synthetic_world(nusc, keyframe_tokens):
    # whole keyframes of 10 sweeps: every reason, bit for bit; and the voxels of what is kept
    for token in keyframe_tokens[::5]:
        agg = aggregate_sweeps(nusc, token)
        fast, slow = denoise(agg, compiled=True), denoise(agg, compiled=False)
        assert fast.counts["outlier"] > 100 and fast.counts["out_of_range"] > 0
        np.testing.assert_array_equal(fast.reason, slow.reason)
        pts = agg.points[fast.keep]
        grid = PRESETS["tiny"].lidar_grid
        a, b = voxelize(pts, grid, compiled=True), voxelize(pts, grid, compiled=False)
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
    grid = GridSpec(cfg.pc_range, (0.1, 0.1, 0.1))
    a, b = voxelize(wide, grid, 10, compiled=True), voxelize(wide, grid, 10, compiled=False)
    for name in ("coords", "counts", "num_points", "features"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
