"""tacocc_prep.lidar.aggregate: multi-sweep aggregation (against the devkit), on both paths."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from lidar_testdata import LIDAR_TO_EGO, transform

from tacocc.errors import DataError
from tacocc.geometry import make_transform
from tacocc_prep.lidar import (
    LidarConfig,
    LidarFileRef,
    aggregate_refs,
    aggregate_sweeps,
    read_pcd_bin,
)
from tacocc_prep.lidar.aggregate import _transform_into, sweep_into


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
        np.testing.assert_allclose(agg.points[rows, :3], transform(agg.sweep_to_keyframe[f], raw[:, :3]), atol=1e-4)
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


@pytest.mark.parametrize("scale", [1.0, 255.0])
def test_sweep_into_equals_the_numpy_transform(scale):
    from tacocc.geometry import make_transform

    rng = np.random.default_rng(7)
    raw = (rng.normal(0, 30, (5000, 5)) * [1, 1, 0.1, 0.01, 1]).astype(np.float32)
    turn = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T = make_transform(turn * np.sign(np.linalg.det(turn)), rng.normal(0, 5, 3))
    got = np.empty_like(raw)
    sweep_into(T, raw, got, scale, 0.35)
    want = np.empty_like(raw)
    _transform_into(T, raw, want)
    want[:, 3] = raw[:, 3] if scale == 1.0 else raw[:, 3] * np.float32(scale)
    want[:, 4] = 0.35
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize(
    "row, column, value",
    [
        (None, 3, 0.0),
        (3, 3, -1.0),
        (7, 3, 256.0),
        (0, 3, np.nan),
        (5, 4, 2.5),
        (9, 4, np.nan),
        (2, 4, 32.0),
        (4, 4, -1.0),
    ],
)
def test_sweep_into_finds_the_first_row_that_is_not_the_sensors(row, column, value):
    from tacocc_prep.lidar.sensor import hdl32e

    rng = np.random.default_rng(11)
    raw = np.zeros((12, 5), np.float32)
    raw[:, :3] = rng.normal(0, 10, (12, 3))
    raw[:, 3] = rng.integers(0, 256, 12)  # intensity 0..255, ring 0..31: the HDL-32E's
    raw[:, 4] = rng.integers(0, 32, 12)
    if row is not None:
        raw[row, column] = value
        raw[row + 1, column] = value  # a later bad row too: the first one is named
    out = np.empty_like(raw)
    assert sweep_into(np.eye(4), raw, out, 1.0, 0.0, hdl32e()) == (-1 if row is None else row)
    np.testing.assert_array_equal(out[:, :4], raw[:, :4])  # the rows moved all the same
