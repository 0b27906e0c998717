"""Lidar prep: reading `.pcd.bin`, multi-sweep aggregation (against the devkit), filtering, voxelization."""

from __future__ import annotations

import os
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tacocc.errors import DataError
from tacocc.geometry import make_transform
from tacocc_prep import lidar_kernels
from tacocc_prep.lidar import (
    NUSCENES_EGO_BOX_MAX,
    NUSCENES_EGO_BOX_MIN,
    LidarConfig,
    LidarFileRef,
    aggregate_refs,
    aggregate_sweeps,
    denoise,
    read_pcd_bin,
    voxelize,
)
from tacocc_prep.lidar_denoise import OUTLIER_SEARCHES, REASONS, denoise_points, isolated_spherical, sorted_order

# nuScenes LIDAR_TOP calibration: sensor x -> ego -y, sensor y -> ego x, at (0.94, 0, 1.84) m.
LIDAR_TO_EGO = make_transform(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), (0.943713, 0.0, 1.84023))
FAR_EGO = make_transform(np.eye(3), (1000.0, 0.0, 0.0))  # a calibration that keeps the ego box off a test cloud
NO_OUTLIERS = LidarConfig(outlier_min_neighbors=0)
CODE = {name: i + 1 for i, name in enumerate(REASONS)}


@pytest.fixture(params=[False, True], ids=["numpy", "numba"])
def kernels(request, monkeypatch):
    """Runs a test on both implementations of the lidar loops: numpy and ``tacocc_prep.lidar_kernels``
    (numba, a dependency of the prep extra: its absence fails the numba run, it does not skip it)."""
    if request.param:
        assert lidar_kernels.AVAILABLE, "numba does not import"
    monkeypatch.setattr(lidar_kernels, "AVAILABLE", request.param)
    return request.param


def _ego_to_lidar(p_ego) -> np.ndarray:
    p = np.asarray(p_ego, dtype=np.float64).reshape(-1, 3)
    inv = np.linalg.inv(LIDAR_TO_EGO)
    return p @ inv[:3, :3].T + inv[:3, 3]


def _cloud(xyz) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    return np.concatenate([xyz, np.zeros((len(xyz), 2))], axis=1).astype(np.float32)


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


def _sensor_file(tmp_path, rows) -> Path:
    path = tmp_path / "n015__LIDAR_TOP__1533151603547590.pcd.bin"
    path.write_bytes(np.asarray(rows, dtype="<f4").tobytes())
    return path


def test_read_pcd_bin_checks_the_sensors_columns(tmp_path):
    """With the sensor named, a file is refused, naming it and the sample, when its ring column is no
    beam index or its intensity is out of range: a 4-column file of a size that divides by 20 bytes
    reads as 5 shifted columns and fails so, where the devkit reads it without a word."""
    from tacocc_prep.lidar_sensor import hdl32e, hdl64e

    good = [[1.5, -2.0, 0.3, 17.0, 0.0], [10.0, 4.0, -1.2, 255.0, 31.0]]
    np.testing.assert_array_equal(read_pcd_bin(_sensor_file(tmp_path, good), sensor=hdl32e()), np.float32(good))
    four = np.array([[1.5, -2.0, 0.3, 17.0]] * 5, np.float32)  # 80 bytes: reads as 4 rows of 5
    cases = [
        ([[1.5, -2.0, 0.3, 17.0, 3.5]], "column 5 (ring) holds 3.5 at point 0, not a beam index 0..31"),
        ([[1.5, -2.0, 0.3, 17.0, 3.0], [1.0, 1.0, 1.0, 1.0, 32.0]], "holds 32 at point 1"),
        ([[1.5, -2.0, 0.3, 256.0, 3.0]], "column 4 (intensity) holds 256 at point 0, outside HDL-32E's 0..255"),
        ([[1.5, -2.0, 0.3, -1.0, 3.0]], "holds -1 at point 0"),
        (four.reshape(-1, 5), "or not 5 columns"),
    ]
    for rows, words in cases:
        path = _sensor_file(tmp_path, rows)
        with pytest.raises(DataError) as err:
            read_pcd_bin(path, token="tok9", sensor=hdl32e())
        message = str(err.value)
        assert message.startswith(f"{path} (sample tok9): ") and words in message and "\n" not in message, message
    # KITTI's remission is 0..1 and its files have no ring column
    kitti = tmp_path / "000000.bin"
    kitti.write_bytes(np.array([[1.0, 2.0, 0.5, 0.4], [3.0, 1.0, 0.0, 1.0]], "<f4").tobytes())
    assert read_pcd_bin(kitti, columns=4, sensor=hdl64e()).shape == (2, 4)
    kitti.write_bytes(np.array([[1.0, 2.0, 0.5, 40.0]], "<f4").tobytes())  # an intensity in 0..255: not KITTI's
    with pytest.raises(DataError, match="outside HDL-64E's 0..1"):
        read_pcd_bin(kitti, columns=4, sensor=hdl64e())


@pytest.mark.parametrize(
    "content, words",
    [
        (None, "missing"),
        (b"", "empty"),
        (np.zeros(5 * 6, "<f4").tobytes()[:-3], "117 bytes, not a multiple of 20"),  # cut mid-point
        (np.zeros((3, 4), "<f4").tobytes(), "48 bytes, not a multiple of 20"),  # 4 columns: the devkit misreads it
    ],
)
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


def test_aggregate_names_the_damaged_sweep_and_the_sample(nusc, tmp_path, keyframe_tokens):
    token = keyframe_tokens[1]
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
@pytest.mark.usefixtures("kernels")
def test_aggregation_equals_the_devkit_multisweep(nusc, keyframe_tokens):
    from nuscenes.utils.data_classes import LidarPointCloud

    for token in keyframe_tokens:
        ours = aggregate_sweeps(nusc, token, LidarConfig(nsweeps=10))
        ref, times = LidarPointCloud.from_file_multisweep(
            nusc, nusc.get("sample", token), "LIDAR_TOP", "LIDAR_TOP", nsweeps=10
        )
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


@pytest.mark.usefixtures("kernels")
def test_aggregation_provenance_and_time_lags_by_hand(nusc, synth_dir, keyframe_tokens):
    # The session world: 3 sweeps 0.05 s apart before each keyframe, keyframes 0.5 s apart. Going back
    # from a scene's third keyframe: itself, its 3 sweeps, the second keyframe and its 3 sweeps, the
    # first keyframe and one of its sweeps make the 10.
    first, _, third = keyframe_tokens[:3]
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


@pytest.mark.usefixtures("kernels")
def test_aggregate_refs_worked_by_hand(tmp_path):
    # Keyframe: ego at (10, 0, 0), no rotation. Sweep 50 ms earlier: ego at (8, 0, 0) turned 90 degrees
    # left. Sensors sit 1 m above the ego origin. The sweep's point (1, 0, 0) in its sensor frame is
    # (8, 1, 1) in the world, so (-2, 1, 0) in the keyframe's sensor frame.
    up = make_transform(np.eye(3), (0.0, 0.0, 1.0))
    left = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    (tmp_path / "key.pcd.bin").write_bytes(np.array([[0.5, 0.0, 0.0, 7, 3]], "<f4").tobytes())
    (tmp_path / "sweep.pcd.bin").write_bytes(np.array([[1.0, 0.0, 0.0, 9, 1], [0, 0, 2, 1, 1]], "<f4").tobytes())
    refs = [
        LidarFileRef(str(tmp_path / "key.pcd.bin"), 1_000_000, up, make_transform(np.eye(3), (10.0, 0.0, 0.0))),
        LidarFileRef(str(tmp_path / "sweep.pcd.bin"), 950_000, up, make_transform(left, (8.0, 0.0, 0.0))),
    ]
    agg = aggregate_refs(refs, "tok", LidarConfig(nsweeps=10))
    np.testing.assert_allclose(agg.points, [[0.5, 0, 0, 7, 0], [-2, 1, 0, 9, 0.05], [-2, 0, 2, 1, 0.05]], atol=1e-6)
    np.testing.assert_array_equal(agg.source_file, [0, 1, 1])
    np.testing.assert_array_equal(agg.source_index, [0, 0, 1])
    assert agg.files == (str(tmp_path / "key.pcd.bin"), str(tmp_path / "sweep.pcd.bin"))
    assert len(aggregate_refs(refs, "tok", LidarConfig(nsweeps=1)).points) == 1


@pytest.mark.usefixtures("kernels")
def test_aggregation_refuses_another_sensors_sweep_naming_it(tmp_path):
    """The compiled loop checks the columns in the pass that moves them, numpy on reading: the same
    refusal, naming the file, the sample and the first bad point, on both paths."""
    up = make_transform(np.eye(3), (0.0, 0.0, 1.0))
    good = np.array([[0.5, 0.0, 0.0, 7, 3], [1.0, 2.0, 0.0, 9, 30]], "<f4")
    (tmp_path / "key.pcd.bin").write_bytes(good.tobytes())
    bad = good.copy()
    bad[1, 4] = 40.0  # ring 40 on a 32-beam sensor
    (tmp_path / "sweep.pcd.bin").write_bytes(bad.tobytes())
    refs = [
        LidarFileRef(str(tmp_path / "key.pcd.bin"), 1_000_000, up, np.eye(4)),
        LidarFileRef(str(tmp_path / "sweep.pcd.bin"), 950_000, up, np.eye(4)),
    ]
    with pytest.raises(DataError) as err:
        aggregate_refs(refs, "tok7", LidarConfig(nsweeps=10))
    assert str(err.value).startswith(f"{tmp_path / 'sweep.pcd.bin'} (sample tok7): column 5 (ring) holds 40 at point 1")
    assert len(aggregate_refs(refs, "tok7", LidarConfig(nsweeps=10, check_files=False)).points) == 4


def _transform(T, xyz):
    return xyz @ T[:3, :3].T + T[:3, 3]


# --- filtering ------------------------------------------------------------------------------------
@pytest.mark.usefixtures("kernels")
def test_ego_box_in_each_sweeps_own_ego_frame():
    z_roof = NUSCENES_EGO_BOX_MAX[2] - 0.05
    p_ego = [
        (-0.5, 0.0, z_roof),  # on the roof, 1.45 m behind the lidar: ego
        (3.85, 0.5, 1.0),  # bonnet, inside the 0.1 m margin: ego
        (3.95, 0.5, 1.0),  # 5 cm beyond the margin: kept
        (3.85, 0.98, 0.0),  # the ground beside the car: the box bottom is raised, kept
        (-0.5, 0.0, NUSCENES_EGO_BOX_MAX[2] + 0.15),  # above the roof beyond the margin: kept
        (3.88, -1.03, 0.12),  # the bonnet's low corner, the box's point farthest from the lidar: ego
        (3.88, -1.03, 0.08),  # 2 cm below it, under the raised bottom: kept
    ]
    res = denoise_points(_cloud(_ego_to_lidar(p_ego)), NO_OUTLIERS, lidar_to_ego=LIDAR_TO_EGO)
    np.testing.assert_array_equal(res.reason, [CODE["ego"], CODE["ego"], 0, 0, 0, CODE["ego"], 0])
    assert res.counts == {
        "non_finite": 0,
        "too_close": 0,
        "ego": 3,
        "below_ground": 0,
        "out_of_range": 0,
        "outlier": 0,
        "kept": 4,
    }

    # A roof return of a sweep taken 5 m earlier lies 5 m behind the keyframe's car (lidar y is forward):
    # it is the ego's when it comes from that sweep, and a real point when it comes from the keyframe.
    back = make_transform(np.eye(3), (0.0, -5.0, 0.0))  # that sweep's sensor frame -> the keyframe's
    roof_then = _transform(back, _ego_to_lidar((-0.5, 0.0, z_roof)))
    points = _cloud(np.concatenate([roof_then, roof_then]))
    res = denoise_points(
        points,
        NO_OUTLIERS,
        lidar_to_ego=LIDAR_TO_EGO,
        sweep_to_keyframe=np.stack([np.eye(4), back]),
        source_file=np.array([1, 0]),
    )
    np.testing.assert_array_equal(res.reason, [CODE["ego"], 0])


@pytest.mark.usefixtures("kernels")
def test_non_finite_too_close_and_out_of_range_at_the_exact_boundary():
    below_50 = float(np.nextafter(np.float32(50.0), np.float32(0.0)))
    xyz = [
        (np.nan, 10.05, 0.05),
        (10.05, np.inf, 0.05),
        (0.0, 0.6, 0.0),  # 0.6 m from the sensor (min_range 1 m), off the ego box (0.94 m ahead of the lidar)
        (-50.0, 10.05, 0.05),
        (below_50, 10.05, 0.05),
        (50.0, 10.05, 0.05),  # lower bound in, upper bound out
        (10.05, -50.0, -5.0),
        (10.05, below_50, 0.05),
        (10.05, 50.0, 0.05),
        (10.05, 10.05, float(np.nextafter(np.float32(3.0), np.float32(0.0)))),
        (10.05, 10.05, 3.0),
        (10.05, 10.05, -5.01),
    ]
    # the last point, 3.2 m below the road at 14 m, is also a mirror ghost: the range's bounds are what is
    # tested here, so the ghost rule is set aside
    res = denoise_points(_cloud(xyz), replace(NO_OUTLIERS, ghost_margin=100.0), lidar_to_ego=LIDAR_TO_EGO)
    nf, tc, oor = CODE["non_finite"], CODE["too_close"], CODE["out_of_range"]
    np.testing.assert_array_equal(res.reason, [nf, nf, tc, 0, 0, oor, 0, 0, oor, 0, oor, oor])
    np.testing.assert_array_equal(res.keep, res.reason == 0)
    # voxelize agrees on what is inside, and where the bounds fall
    vox = voxelize(_cloud(xyz))
    assert len(vox.coords) == 6 and vox.counts.sum() == 6  # the too-close point is inside the grid
    assert {tuple(c) for c in vox.coords} == {
        (500, 506, 50),
        (0, 600, 50),
        (999, 600, 50),
        (600, 0, 0),
        (600, 999, 50),
        (600, 600, 79),
    }


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("search", OUTLIER_SEARCHES)
def test_outlier_radius_grows_with_range_and_counts_other_points(search):
    cfg = LidarConfig(outlier_min_neighbors=1, outlier_radius=0.03, outlier_radius_per_m=0.02, outlier_search=search)
    # Pairs 0.3 m apart: r(5 m) = 0.1 m (isolated), r(40 m) = 0.8 m (not). A triple 0.04 m apart at 5 m.
    xyz = np.array([(0, 5, 0), (0.3, 5, 0), (0, 40, 0), (0.3, 40, 0), (5, 0, 0), (5, 0.04, 0), (5, 0.08, 0)])
    res = denoise_points(_cloud(xyz), cfg, lidar_to_ego=FAR_EGO)
    np.testing.assert_array_equal(res.reason, [CODE["outlier"]] * 2 + [0] * 5)
    cfg2 = LidarConfig(outlier_min_neighbors=2, outlier_radius=0.03, outlier_radius_per_m=0.02, outlier_search=search)
    res2 = denoise_points(_cloud(xyz), cfg2, lidar_to_ego=FAR_EGO)
    # with k = 2 the pairs go (one other each); each point of the triple has 2 others within 0.1 m
    np.testing.assert_array_equal(res2.reason, [CODE["outlier"]] * 4 + [0] * 3)
    # a lone point has no neighbour at all; no points, no decisions
    np.testing.assert_array_equal(
        denoise_points(_cloud([(5, 5, 0)]), cfg, lidar_to_ego=FAR_EGO).reason, [CODE["outlier"]]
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
    res = denoise_points(_cloud(trio + lifted), cfg, lidar_to_ego=FAR_EGO)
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


@pytest.mark.usefixtures("kernels")
def test_too_close_is_measured_from_each_sweeps_own_moved_and_turned_sensor():
    # The sweep's sensor sat 6 m ahead of the keyframe's, turned 90 degrees: a point 0.5 m beside it is
    # too close for that sweep and fine for the keyframe; the same point from the keyframe is 6 m away.
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    sweep_to_key = make_transform(turn, (0.0, 6.0, 0.0))
    p_near_sweep = (0.5, 6.0, 0.0)
    p_near_key = (0.0, 0.7, 0.3)
    points = _cloud([p_near_sweep, p_near_sweep, p_near_key, p_near_key])
    res = denoise_points(
        points,
        NO_OUTLIERS,
        lidar_to_ego=FAR_EGO,
        sweep_to_keyframe=np.stack([np.eye(4), sweep_to_key]),
        source_file=np.array([1, 0, 1, 0]),
    )
    np.testing.assert_array_equal(res.reason, [CODE["too_close"], 0, 0, CODE["too_close"]])
    # the same points file by file (the slice-per-file path), with a file between that holds no point
    by_file = denoise_points(
        points[[1, 3, 0, 2]],
        NO_OUTLIERS,
        lidar_to_ego=FAR_EGO,
        sweep_to_keyframe=np.stack([np.eye(4), np.eye(4), sweep_to_key]),
        source_file=np.array([0, 0, 2, 2]),
    )
    np.testing.assert_array_equal(by_file.reason, [0, CODE["too_close"], CODE["too_close"], 0])


@pytest.mark.usefixtures("kernels")
def test_sorted_order_is_a_stable_argsort():
    rng = np.random.default_rng(1)
    for keys in (
        rng.integers(0, 50, 1000),
        rng.integers(0, 2**40, 1000),
        rng.integers(0, 2**62, 1000),
        np.zeros(0, np.int64),
        np.array([7]),
    ):
        order, sorted_keys = sorted_order(keys)
        np.testing.assert_array_equal(order, np.argsort(keys, kind="stable"))
        np.testing.assert_array_equal(sorted_keys, np.sort(keys))


def test_denoiser_on_the_synthetic_world(nusc, synth_dir, keyframe_tokens):
    noise = removed_noise = real = kept_real = ego = kept_ego = 0
    for token in keyframe_tokens:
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


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="max_points_per_voxel"):
        LidarConfig(max_points_per_voxel=0)
    with pytest.raises(ValueError, match="outlier_search must be one of spherical, open3d"):
        LidarConfig(outlier_search="kdtree")
    with pytest.raises(ValueError, match="whole number"):
        LidarConfig(voxel_size=(0.3, 0.3, 0.3))
    with pytest.raises(ValueError, match="ego_box_min"):
        LidarConfig(ego_box_min=NUSCENES_EGO_BOX_MAX, ego_box_max=NUSCENES_EGO_BOX_MIN)
    assert LidarConfig().lidar_grid.shape == (1000, 1000, 80)


# --- the sensor's neighbourhood and mirror ghosts ----------------------------------------------------
def test_neighbourhood_from_the_sensor_and_the_sweeps():
    """r(d) / d is 1.5 beam steps or 0.035, the larger: the HDL-32E's 41.34 / 31 = 1.334 degrees give
    1.5 x 0.02328 = 0.0349, so 0.035; the HDL-64E's 26.8 / 63 = 0.425 degrees give 0.0111, so 0.035
    too (rough ground and leaves spread returns more than its beams are apart); a coarser 16-beam sensor
    (2 degrees apart) gives 0.0524. The neighbour count: 1 for one sweep, one more per 3 sweeps added."""
    from tacocc_prep.lidar_sensor import LidarSensor, hdl32e, hdl64e

    assert abs(hdl32e().beam_step_rad - np.deg2rad(41.34 / 31)) < 1e-12
    assert LidarConfig(sensor=hdl32e()).outlier_slope == 0.035
    assert LidarConfig(sensor=hdl64e(), point_columns=4).outlier_slope == 0.035
    vlp16 = LidarSensor("VLP-16", 16, 15.0, -15.0, 0.2, 255.0, True)
    assert abs(LidarConfig(sensor=vlp16).outlier_slope - 1.5 * np.deg2rad(2.0)) < 1e-12
    assert LidarConfig(outlier_radius_per_m=0.018).outlier_slope == 0.018
    assert [LidarConfig(nsweeps=n).outlier_neighbors for n in (1, 2, 3, 4, 7, 10)] == [1, 1, 1, 2, 3, 4]
    assert LidarConfig(nsweeps=10, outlier_min_neighbors=0).outlier_neighbors == 0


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
    res = denoise_points(_cloud(xyz), cfg, lidar_to_ego=FAR_EGO)
    np.testing.assert_array_equal(res.reason, [0, 0, 0, 0, CODE["outlier"]])


@pytest.mark.usefixtures("kernels")
def test_mirror_ghosts_below_the_road_by_hand():
    """Below ``ground_z`` (0: the nuScenes ego frame's road) by more than 1 m + 0.1 rho: at rho = 10 m a
    point 1.9 m down is a ditch or a falling road (kept), 2.1 m down a ghost; at rho = 20 m, 2.9 m down
    is kept and 3.1 m down is not. KITTI's velodyne frame is its ego frame, its road at z = -1.73."""
    p_ego = [(10.0, 0.0, -1.9), (10.0, 0.0, -2.1), (20.0, 0.0, -2.9), (20.0, 0.0, -3.1), (10.0, 3.0, 0.2)]
    res = denoise_points(_cloud(_ego_to_lidar(p_ego)), NO_OUTLIERS, lidar_to_ego=LIDAR_TO_EGO)
    bg = CODE["below_ground"]
    np.testing.assert_array_equal(res.reason, [0, bg, 0, bg, 0])
    kitti = replace(NO_OUTLIERS, ground_z=-1.73)
    res = denoise_points(_cloud([(20.0, 0.0, -1.73 - 2.9), (20.0, 0.0, -1.73 - 3.1)]), kitti, lidar_to_ego=np.eye(4))
    np.testing.assert_array_equal(res.reason, [0, bg])


def test_surface_returns_are_the_kept_and_those_only_outside_the_grid():
    xyz = [(10.05, 10.05, 0.05), (10.05, 60.0, 0.05), (10.05, 10.05, -5.01), (0.0, 0.6, 0.0), (np.nan, 1.0, 1.0)]
    res = denoise_points(_cloud(xyz), replace(NO_OUTLIERS, ghost_margin=100.0), lidar_to_ego=LIDAR_TO_EGO)
    np.testing.assert_array_equal(res.surface_returns, [True, True, True, False, False])
    res = denoise_points(_cloud(xyz), NO_OUTLIERS, lidar_to_ego=LIDAR_TO_EGO)  # -5 m at rho 15: a ghost
    np.testing.assert_array_equal(res.surface_returns, [True, True, False, False, False])
