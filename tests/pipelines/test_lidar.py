"""Lidar prep: reading `.pcd.bin`, multi-sweep aggregation (against the devkit), filtering, voxelization."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipelines.lidar import (NUSCENES_EGO_BOX_MAX, NUSCENES_EGO_BOX_MIN, LidarConfig, LidarFileRef, aggregate_refs,
                             aggregate_sweeps, denoise, read_pcd_bin, voxelize)
from pipelines.lidar_denoise import REASONS, denoise_points
from tacocc.errors import DataError
from tacocc.geometry import make_transform

# nuScenes LIDAR_TOP calibration: sensor x -> ego -y, sensor y -> ego x, at (0.94, 0, 1.84) m.
LIDAR_TO_EGO = make_transform(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), (0.943713, 0.0, 1.84023))
FAR_EGO = make_transform(np.eye(3), (1000.0, 0.0, 0.0))  # a calibration that keeps the ego box off a test cloud
NO_OUTLIERS = LidarConfig(outlier_min_neighbors=0)
CODE = {name: i + 1 for i, name in enumerate(REASONS)}


def _ego_to_lidar(p_ego) -> np.ndarray:
    p = np.asarray(p_ego, dtype=np.float64).reshape(-1, 3)
    inv = np.linalg.inv(LIDAR_TO_EGO)
    return p @ inv[:3, :3].T + inv[:3, 3]


def _cloud(xyz) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    return np.concatenate([xyz, np.zeros((len(xyz), 2))], axis=1).astype(np.float32)


def _scene_keyframes(nusc):
    out = []
    for scene in nusc.scene:
        token = scene["first_sample_token"]
        while token:
            out.append(token)
            token = nusc.get("sample", token)["next"]
    return out


def _truth_flags(synth_dir: Path, sweeps) -> np.ndarray:
    flags = np.empty(len(sweeps.points), np.uint8)
    for f, name in enumerate(sweeps.files):
        truth = np.load(synth_dir / "ground_truth" / "lidar" / (Path(name).name + ".npy"))
        rows = sweeps.source_file == f
        flags[rows] = truth[sweeps.source_index[rows], 0]
    return flags


# --- reading --------------------------------------------------------------------------------------
def test_read_pcd_bin_round_trip(tmp_path):
    pts = np.arange(35, dtype=np.float32).reshape(7, 5)
    (tmp_path / "a.pcd.bin").write_bytes(pts.astype("<f4").tobytes())
    out = read_pcd_bin(tmp_path / "a.pcd.bin")
    assert out.dtype == np.float32 and out.shape == (7, 5)
    np.testing.assert_array_equal(out, pts)


@pytest.mark.parametrize("content, words", [
    (None, "missing"),
    (b"", "empty"),
    (np.zeros(5 * 6, "<f4").tobytes()[:-3], "117 bytes, not a multiple of 20"),  # cut mid-point
    (np.zeros((3, 4), "<f4").tobytes(), "48 bytes, not a multiple of 20"),  # 4 columns: the devkit misreads it
])
def test_read_pcd_bin_rejects_bad_files_naming_file_and_token(tmp_path, content, words):
    path = tmp_path / "n015__LIDAR_TOP__1533151603547590.pcd.bin"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DataError) as err:
        read_pcd_bin(path, token="tok123")
    message = str(err.value)
    assert "\n" not in message and words in message
    assert message.startswith(f"{path} (sample tok123): ")
    assert err.value.path == str(path) and err.value.token == "tok123"


class _Relocated:
    """A NuScenes whose files are read from another dataroot (to damage copies, not the session data)."""

    def __init__(self, nusc, dataroot: Path) -> None:
        self._nusc, self.dataroot = nusc, str(dataroot)

    def get(self, table: str, token: str):
        return self._nusc.get(table, token)


def test_aggregate_names_the_damaged_sweep_and_the_sample(nusc, tmp_path):
    token = _scene_keyframes(nusc)[1]
    files = aggregate_sweeps(nusc, token).files
    for name in files:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(os.path.join(nusc.dataroot, name), tmp_path / name)
    damaged = tmp_path / files[2]
    damaged.write_bytes(damaged.read_bytes()[:-8])
    with pytest.raises(DataError, match=rf"^{re.escape(str(damaged))} \(sample {token}\): .*not a multiple of 20"):
        aggregate_sweeps(_Relocated(nusc, tmp_path), token)
    with pytest.raises(DataError, match="not in the sample table"):
        aggregate_sweeps(nusc, "no-such-token")


# --- aggregation ----------------------------------------------------------------------------------
def test_aggregation_equals_the_devkit_multisweep(nusc):
    from nuscenes.utils.data_classes import LidarPointCloud

    for token in _scene_keyframes(nusc):
        ours = aggregate_sweeps(nusc, token, LidarConfig(nsweeps=10))
        ref, times = LidarPointCloud.from_file_multisweep(nusc, nusc.get("sample", token), "LIDAR_TOP", "LIDAR_TOP",
                                                          nsweeps=10)
        # The devkit drops |x| < 1 and |y| < 1 in each sweep's own sensor frame; so do we, here only.
        close = np.zeros(len(ours.points), bool)
        for f, name in enumerate(ours.files):
            raw = read_pcd_bin(os.path.join(nusc.dataroot, name))
            rows = ours.source_file == f
            hit = (np.abs(raw[:, 0]) < 1.0) & (np.abs(raw[:, 1]) < 1.0)
            close[rows] = hit[ours.source_index[rows]]
        assert close.any()
        kept = ours.points[~close]
        assert kept.shape == (ref.points.shape[1], 5)
        np.testing.assert_allclose(kept[:, :4], ref.points.T, atol=1e-5)
        np.testing.assert_allclose(kept[:, 4], times[0], atol=1e-6)


def test_aggregation_provenance_and_time_lags_by_hand(nusc, synth_dir):
    # The session world: 3 sweeps 0.05 s apart before each keyframe, keyframes 0.5 s apart. Going back
    # from a scene's third keyframe: itself, its 3 sweeps, the second keyframe and its 3 sweeps, the
    # first keyframe and one of its sweeps make the 10.
    first, _, third = _scene_keyframes(nusc)[:3]
    agg = aggregate_sweeps(nusc, third)
    np.testing.assert_allclose(agg.time_lags, [0, 0.05, 0.10, 0.15, 0.5, 0.55, 0.60, 0.65, 1.0, 1.05], atol=1e-9)
    assert agg.files[0].startswith("samples/LIDAR_TOP/") and agg.files[4].startswith("samples/LIDAR_TOP/")
    assert all(f.startswith("sweeps/LIDAR_TOP/") for f in agg.files[1:4] + agg.files[5:8])
    np.testing.assert_allclose(aggregate_sweeps(nusc, first).time_lags, [0, 0.05, 0.10, 0.15], atol=1e-9)
    np.testing.assert_allclose(aggregate_sweeps(nusc, first, LidarConfig(nsweeps=2)).time_lags, [0, 0.05], atol=1e-9)
    np.testing.assert_array_equal(agg.points[:, 4], agg.time_lags[agg.source_file].astype(np.float32))

    # Every point is traceable: intensity and the row count per file come from the raw files.
    for f, name in enumerate(agg.files):
        raw = read_pcd_bin(os.path.join(nusc.dataroot, name))
        rows = agg.source_file == f
        np.testing.assert_array_equal(agg.source_index[rows], np.arange(len(raw)))
        np.testing.assert_array_equal(agg.points[rows, 3], raw[:, 3])
        np.testing.assert_allclose(agg.points[rows, :3], _transform(agg.sweep_to_keyframe[f], raw[:, :3]), atol=1e-4)
    np.testing.assert_allclose(agg.sweep_to_keyframe[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(agg.lidar_to_ego[0], LIDAR_TO_EGO, atol=1e-6)


def test_aggregate_refs_worked_by_hand(tmp_path):
    # Keyframe: ego at (10, 0, 0), no rotation. Sweep 50 ms earlier: ego at (8, 0, 0) turned 90 degrees
    # left. Sensors sit 1 m above the ego origin. The sweep's point (1, 0, 0) in its sensor frame is
    # (8, 1, 1) in the world, so (-2, 1, 0) in the keyframe's sensor frame.
    up = make_transform(np.eye(3), (0.0, 0.0, 1.0))
    left = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    (tmp_path / "key.pcd.bin").write_bytes(np.array([[0.5, 0.0, 0.0, 7, 3]], "<f4").tobytes())
    (tmp_path / "sweep.pcd.bin").write_bytes(np.array([[1.0, 0.0, 0.0, 9, 1], [0, 0, 2, 1, 1]], "<f4").tobytes())
    refs = [LidarFileRef(str(tmp_path / "key.pcd.bin"), 1_000_000, up, make_transform(np.eye(3), (10.0, 0.0, 0.0))),
            LidarFileRef(str(tmp_path / "sweep.pcd.bin"), 950_000, up, make_transform(left, (8.0, 0.0, 0.0)))]
    agg = aggregate_refs(refs, "tok", LidarConfig(nsweeps=10))
    np.testing.assert_allclose(agg.points, [[0.5, 0, 0, 7, 0], [-2, 1, 0, 9, 0.05], [-2, 0, 2, 1, 0.05]], atol=1e-6)
    np.testing.assert_array_equal(agg.source_file, [0, 1, 1])
    np.testing.assert_array_equal(agg.source_index, [0, 0, 1])
    assert agg.files == (str(tmp_path / "key.pcd.bin"), str(tmp_path / "sweep.pcd.bin"))
    assert len(aggregate_refs(refs, "tok", LidarConfig(nsweeps=1)).points) == 1


def _transform(T, xyz):
    return xyz @ T[:3, :3].T + T[:3, 3]


# --- filtering ------------------------------------------------------------------------------------
def test_ego_box_in_each_sweeps_own_ego_frame():
    z_roof = NUSCENES_EGO_BOX_MAX[2] - 0.05
    p_ego = [
        (-0.5, 0.0, z_roof),  # on the roof, 1.45 m behind the lidar: ego
        (3.85, 0.5, 1.0),  # bonnet, inside the 0.1 m margin: ego
        (3.95, 0.5, 1.0),  # 5 cm beyond the margin: kept
        (3.85, 0.98, 0.0),  # the ground beside the car: the box bottom is raised, kept
        (-0.5, 0.0, NUSCENES_EGO_BOX_MAX[2] + 0.15),  # above the roof beyond the margin: kept
    ]
    res = denoise_points(_cloud(_ego_to_lidar(p_ego)), NO_OUTLIERS, lidar_to_ego=LIDAR_TO_EGO)
    np.testing.assert_array_equal(res.reason, [CODE["ego"], CODE["ego"], 0, 0, 0])
    assert res.counts == {"non_finite": 0, "too_close": 0, "ego": 2, "out_of_range": 0, "outlier": 0, "kept": 3}

    # A roof return of a sweep taken 5 m earlier lies 5 m behind the keyframe's car (lidar y is forward):
    # it is the ego's when it comes from that sweep, and a real point when it comes from the keyframe.
    back = make_transform(np.eye(3), (0.0, -5.0, 0.0))  # that sweep's sensor frame -> the keyframe's
    roof_then = _transform(back, _ego_to_lidar((-0.5, 0.0, z_roof)))
    points = _cloud(np.concatenate([roof_then, roof_then]))
    res = denoise_points(points, NO_OUTLIERS, lidar_to_ego=LIDAR_TO_EGO,
                         sweep_to_keyframe=np.stack([np.eye(4), back]), source_file=np.array([1, 0]))
    np.testing.assert_array_equal(res.reason, [CODE["ego"], 0])


def test_non_finite_too_close_and_out_of_range_at_the_exact_boundary():
    below_50 = float(np.nextafter(np.float32(50.0), np.float32(0.0)))
    xyz = [
        (np.nan, 10.05, 0.05), (10.05, np.inf, 0.05),
        (0.0, 0.6, 0.0),  # 0.6 m from the sensor (min_range 1 m), off the ego box (0.94 m ahead of the lidar)
        (-50.0, 10.05, 0.05), (below_50, 10.05, 0.05), (50.0, 10.05, 0.05),  # lower bound in, upper bound out
        (10.05, -50.0, -5.0), (10.05, below_50, 0.05), (10.05, 50.0, 0.05),
        (10.05, 10.05, float(np.nextafter(np.float32(3.0), np.float32(0.0)))), (10.05, 10.05, 3.0),
        (10.05, 10.05, -5.01),
    ]
    res = denoise_points(_cloud(xyz), NO_OUTLIERS, lidar_to_ego=LIDAR_TO_EGO)
    nf, tc, oor = CODE["non_finite"], CODE["too_close"], CODE["out_of_range"]
    np.testing.assert_array_equal(res.reason, [nf, nf, tc, 0, 0, oor, 0, 0, oor, 0, oor, oor])
    np.testing.assert_array_equal(res.keep, res.reason == 0)
    # voxelize agrees on what is inside, and where the bounds fall
    vox = voxelize(_cloud(xyz))
    assert len(vox.coords) == 6 and vox.counts.sum() == 6  # the too-close point is inside the grid
    assert {tuple(c) for c in vox.coords} == {(500, 506, 50), (0, 600, 50), (999, 600, 50), (600, 0, 0), (600, 999, 50),
                                             (600, 600, 79)}


def test_outlier_radius_grows_with_range_and_counts_other_points():
    cfg = LidarConfig(outlier_min_neighbors=1, outlier_radius=0.03, outlier_radius_per_m=0.02)
    # Pairs 0.3 m apart: r(5 m) = 0.1 m (isolated), r(40 m) = 0.8 m (not). A triple 0.04 m apart at 5 m.
    xyz = np.array([(0, 5, 0), (0.3, 5, 0), (0, 40, 0), (0.3, 40, 0), (5, 0, 0), (5, 0.04, 0), (5, 0.08, 0)])
    res = denoise_points(_cloud(xyz), cfg, lidar_to_ego=FAR_EGO)
    np.testing.assert_array_equal(res.reason, [CODE["outlier"]] * 2 + [0] * 5)
    res2 = denoise_points(_cloud(xyz), LidarConfig(outlier_min_neighbors=2, outlier_radius=0.03, outlier_radius_per_m=0.02),
                   lidar_to_ego=FAR_EGO)
    # with k = 2 the pairs go (one other each); each point of the triple has 2 others within 0.1 m
    np.testing.assert_array_equal(res2.reason, [CODE["outlier"]] * 4 + [0] * 3)
    # a lone point has no neighbour at all; no points, no decisions
    np.testing.assert_array_equal(denoise_points(_cloud([(5, 5, 0)]), cfg, lidar_to_ego=FAR_EGO).reason, [CODE["outlier"]])
    assert denoise_points(np.zeros((0, 5), np.float32), cfg, lidar_to_ego=FAR_EGO).keep.shape == (0,)


def test_outlier_decisions_match_a_brute_force_count():
    rng = np.random.default_rng(3)
    # dense clumps (the crowded-cell shortcut), sparse far points and uniform clutter
    clumps = rng.normal(0, 0.02, (600, 3)) + rng.uniform(-8, 8, (600, 3)).round(0)
    far = rng.uniform(-45, 45, (500, 3)) * [1, 1, 0.05]
    clutter = rng.uniform(-20, 20, (400, 3)) * [1, 1, 0.1]
    xyz = np.concatenate([clumps, far, clutter])
    cfg = LidarConfig(outlier_min_neighbors=2, outlier_radius=0.05, outlier_radius_per_m=0.03, min_range=0.0)
    res = denoise_points(_cloud(xyz), cfg, lidar_to_ego=FAR_EGO)
    inside = res.reason != CODE["out_of_range"]
    pts = _cloud(xyz)[:, :3].astype(np.float64)
    d = np.linalg.norm(pts, axis=1)
    r = np.maximum(0.05, 0.03 * d)
    pair = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    others = (pair <= r[:, None]).sum(axis=1) - 1
    expected = inside & (others < 2)
    assert 50 < expected.sum() < len(xyz) - 50
    np.testing.assert_array_equal(res.reason == CODE["outlier"], expected)


def test_denoiser_on_the_synthetic_world(nusc, synth_dir):
    noise = removed_noise = real = kept_real = ego = kept_ego = 0
    for token in _scene_keyframes(nusc):
        agg = aggregate_sweeps(nusc, token)
        flags = _truth_flags(synth_dir, agg)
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
def test_voxelize_hand_counted_with_the_cap():
    cfg = LidarConfig(pc_range=(0.0, 0.0, 0.0, 4.0, 4.0, 2.0), voxel_size=(1.0, 1.0, 1.0), max_points_per_voxel=3)
    pts = np.array([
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
    ], dtype=np.float32)
    vox = voxelize(pts, cfg)
    assert vox.grid.shape == (4, 4, 2)
    np.testing.assert_array_equal(vox.coords, [[0, 0, 0], [1, 2, 1], [3, 3, 1]])  # ordered by (x, y, z)
    assert vox.coords.dtype == np.int32
    np.testing.assert_array_equal(vox.counts, [2, 3, 1])
    np.testing.assert_array_equal(vox.num_points, [2, 5, 1])
    np.testing.assert_allclose(vox.features, [
        [0.3, 0.4, 0.5, 2.0, 0.25],
        [1.5, 2.5, 1.5, 20.0, 0.05],
        [3.99, 3.99, 1.99, 7.0, 0.2],
    ], rtol=1e-6)
    np.testing.assert_array_equal(voxelize(pts, cfg).features, vox.features)
    # Reversed, the capped voxel averages its last 3 points instead; the others do not change.
    rev = voxelize(pts[::-1], cfg)
    np.testing.assert_array_equal(rev.coords, vox.coords)
    np.testing.assert_allclose(rev.features[1], [4.4 / 3, 7.4 / 3, 4.4 / 3, 410.0, 0.95 / 3], rtol=1e-6)
    np.testing.assert_allclose(rev.features[[0, 2]], vox.features[[0, 2]], rtol=1e-6)
    empty = voxelize(np.zeros((0, 5), np.float32), cfg)
    assert empty.coords.shape == (0, 3) and empty.features.shape == (0, 5)


def test_voxelize_matches_a_loop_on_the_synthetic_world(nusc):
    agg = aggregate_sweeps(nusc, _scene_keyframes(nusc)[1])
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


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="max_points_per_voxel"):
        LidarConfig(max_points_per_voxel=0)
    with pytest.raises(ValueError, match="whole number"):
        LidarConfig(voxel_size=(0.3, 0.3, 0.3))
    with pytest.raises(ValueError, match="ego_box_min"):
        LidarConfig(ego_box_min=NUSCENES_EGO_BOX_MAX, ego_box_max=NUSCENES_EGO_BOX_MIN)
    assert LidarConfig().lidar_grid.shape == (1000, 1000, 80)
