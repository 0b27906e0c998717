"""`tacocc-prep semantickitti` on a hand-made SemanticKITTI root (tests/pipelines/kitti_testdata.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from kitti_testdata import IMAGE_SIZE, P2, SPEED, TR, expected_labels, write_root, write_sequence

from tacocc.cache.dataset import CacheDataset
from tacocc_prep.cli import main
from tacocc_prep.semantickitti_reader import build_kitti_tasks, read_split_file


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> Path:
    return write_root(tmp_path_factory.mktemp("kitti") / "root")


@pytest.fixture(scope="module")
def kitti_cache(kitti_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("kcache") / "c"
    assert main(["semantickitti", "--kitti-root", str(kitti_root), "--out", str(out), "--quiet"]) == 0
    return out


def _prep(root, out, *extra) -> int:
    return main(["semantickitti", "--kitti-root", str(root), "--out", str(out), "--quiet", *extra])


def test_tasks_follow_the_benchmark_split(kitti_root):
    tasks = build_kitti_tasks(kitti_root, read_split_file(None), None, None, nsweeps=1)
    assert [(t.token, t.split) for t in tasks] == [
        ("08_000000", "val"),
        ("08_000005", "val"),
        ("11_000000", "test"),
        ("11_000005", "test"),
    ]
    assert tasks[0].label_path.endswith("08/voxels/000000.label") and tasks[0].invalid_path.endswith(".invalid")
    assert tasks[2].label_path == ""  # the test set has no labels
    # two scans aggregated: the frame, then the scan before it, 0.1 s earlier, 1 m behind
    t = build_kitti_tasks(kitti_root, read_split_file(None), ["val"], None, nsweeps=2)[1]
    assert [Path(s.path).name for s in t.sweeps] == ["000005.bin", "000004.bin"]
    assert t.sweeps[0].timestamp - t.sweeps[1].timestamp == 100_000
    move = np.linalg.inv(t.sweeps[0].ego_to_global) @ t.sweeps[1].ego_to_global
    assert np.allclose(move[:3, 3], [-SPEED, 0, 0], atol=1e-6)


def test_rows(kitti_cache):
    manifest = json.loads((kitti_cache / "manifest.json").read_text())
    assert manifest["labelset"] == "semantickitti"
    assert manifest["counts"]["by_split"] == {"val": 2, "test": 2}
    ds = CacheDataset(kitti_cache, split="val")
    s = ds[0]
    assert s["sample_token"] == "08_000000" and s["labelset"] == "semantickitti"
    assert np.array_equal(s["labels"], expected_labels(0))
    assert np.array_equal(ds[1]["labels"], expected_labels(5))  # moving-car is car
    # label_counts: 20 classes then ignore
    counts = s["label_counts"]
    assert len(counts) == 21
    lab = expected_labels(0)
    assert counts[9] == (lab == 9).sum() and counts[1] == (lab == 1).sum() and counts[20] == (lab == 255).sum()
    # the camera: K scaled to 384 wide, 4 rows cropped from the top (376 * 384 / 1241 = 116.3 -> 116)
    scale = 384 / IMAGE_SIZE[0]
    K = s["intrinsics"][0]
    assert s["images"].shape == (1, 112, 384, 3) and s["camera_names"] == ["image_2"]
    assert K[0, 0] == pytest.approx(P2[0, 0] * scale, rel=1e-5)
    assert K[1, 2] == pytest.approx(P2[1, 2] * scale - 4, rel=1e-5)
    # lidar_to_image projects like P2 @ Tr scaled, for a point 10 m ahead
    p = np.array([10.0, 1.0, -0.5, 1.0])
    uvw = s["lidar_to_image"][0] @ p
    ref = P2 @ TR @ p
    assert uvw[0] / uvw[2] == pytest.approx(ref[0] / ref[2] * scale, abs=1e-2)
    assert uvw[1] / uvw[2] == pytest.approx(ref[1] / ref[2] * scale - 4, abs=1e-2)
    # remission 0..1 becomes the cache's 0..255 intensity; one scan: time lag 0
    assert 200 < s["points"][:, 3].max() <= 255 and np.all(s["points"][:, 4] == 0)
    assert s["points"][:, 0].min() >= 0 and s["points"][:, 2].min() >= -2  # inside the SSC range


def test_test_frames_have_no_labels(kitti_cache):
    ds = CacheDataset(kitti_cache, split="test")
    s = ds[0]
    assert "labels" not in s and s["target_scene"] == ""
    assert s["points"].shape[0] > 0


def test_rerun_reuses_and_gives_the_same_bytes(kitti_root, kitti_cache, tmp_path):
    out = tmp_path / "again"
    assert _prep(kitti_root, out) == 0
    shard = sorted(kitti_cache.glob("*.parquet"))[0].name
    assert (out / shard).read_bytes() == (kitti_cache / shard).read_bytes()
    assert _prep(kitti_root, out) == 0  # finished shards are verified and kept


@pytest.mark.parametrize(
    "damage, file, message",
    [
        (lambda seq: (seq / "velodyne" / "000000.bin").write_bytes(b"\0" * 18), "000000.bin", "not a multiple of 16"),
        (lambda seq: (seq / "voxels" / "000000.label").write_bytes(b"\0" * 10), "000000.label", "10 bytes, expected"),
        (lambda seq: (seq / "voxels" / "000000.invalid").unlink(), "000000.invalid", "cannot read"),
        (
            lambda seq: (seq / "image_2" / "000000.png").write_bytes(b"not a png"),
            "000000.png",
            "corrupt or unreadable image",
        ),
        (
            lambda seq: (seq / "voxels" / "000000.label").write_bytes(np.full(256 * 256 * 32, 7, "<u2").tobytes()),
            "000000.label",
            "not SemanticKITTI raw ids",
        ),
    ],
)
def test_bad_input_is_named_and_can_be_skipped(tmp_path, capsys, damage, file, message):
    root = tmp_path / "root"
    seq = write_sequence(root, "08")
    damage(seq)
    assert _prep(root, tmp_path / "stop") == 1
    err = capsys.readouterr().err
    assert f"{file} (sample 08_000000): " in err and message in err
    assert _prep(root, tmp_path / "skip", "--on-error", "skip") == 0
    manifest = json.loads((tmp_path / "skip" / "manifest.json").read_text())
    assert [s["token"] for s in manifest["skipped"]] == ["08_000000"]
    assert manifest["counts"]["written"] == 1


def test_bad_calib_and_arguments(tmp_path, capsys):
    root = tmp_path / "root"
    seq = write_sequence(root, "08")
    (seq / "calib.txt").write_text("P0: 1 2 3\n")
    assert _prep(root, tmp_path / "c") == 1
    assert "calib.txt: line 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _prep(tmp_path / "nowhere", tmp_path / "c")
    assert "no sequences/ folder" in capsys.readouterr().err
    write_sequence(root, "08")
    assert _prep(root, tmp_path / "d", "--sequences", "42") == 1
    assert "in none of the splits" in capsys.readouterr().err


def test_split_file(tmp_path):
    root = tmp_path / "root"
    write_sequence(root, "00")
    write_sequence(root, "01")
    split_file = tmp_path / "splits.json"
    split_file.write_text(json.dumps({"train": ["00"], "val": ["01"]}))
    assert _prep(root, tmp_path / "c", "--split-file", str(split_file), "--split", "val") == 0
    assert json.loads((tmp_path / "c" / "manifest.json").read_text())["counts"]["by_split"] == {"val": 2}
