"""`tacocc-prep labels` on the synthetic world: the files, their quality against the world's own labels,
the visibility masks against the world's ray casting, resume after a kill, jobs, and bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tacocc.grid import nuscenes_occ_grid
from tacocc.occupancy import load_occupancy
from tacocc_eval.metrics import ConfusionAccumulator, ConfusionCoder, scores
from tacocc_prep.cli import main
from tacocc_prep.labels.visibility import read_visibility

GRID = nuscenes_occ_grid()
FAST = ["--poisson-depth", "8", "--quiet"]  # a coarser octree: the same steps, quicker


@pytest.fixture(scope="module")
def labels_dir(synth_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("labels") / "occ"
    assert main(["labels", "--dataroot", str(synth_dir / "nuscenes"), "--out", str(out), "--visibility", *FAST]) == 0
    return out


def _files(root: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted((root / "samples").glob("*"))}


def test_one_label_file_per_keyframe_in_the_surroundocc_format(labels_dir, synth_dir):
    labels = sorted((labels_dir / "samples").glob("*.npy"))
    assert [p.name for p in labels] == sorted(p.name for p in (synth_dir / "occupancy" / "samples").glob("*.npy"))
    rows = np.load(labels[0])
    assert rows.dtype == np.uint8 and rows.ndim == 2 and rows.shape[1] == 4 and len(rows) > 10000
    assert rows[:, 3].max() <= 16
    manifest = json.loads((labels_dir / "labels_manifest.json").read_text())
    assert manifest["counts"] == {"scenes": 2, "labels": 6, "skipped": 0}
    assert manifest["config"]["visibility"] and manifest["config"]["poisson_depth"] == 8


def test_labels_agree_with_the_worlds_labels(labels_dir, synth_dir):
    acc, coder = ConfusionAccumulator(17), ConfusionCoder(17)
    for f in sorted((labels_dir / "samples").glob("*.npy")):
        ours = load_occupancy(f, GRID)
        ours[ours == 255] = 0
        acc.add(coder.count(coder.base(load_occupancy(synth_dir / "occupancy" / "samples" / f.name, GRID)), ours))
    s = scores(acc.matrix[0])
    # 3 keyframes with 3 sweeps each see little of their world (benchmarks/bench_labels.py scores longer scenes)
    assert s.geometry_iou > 0.65 and s.miou > 0.35
    assert s.num_defined == 16


def test_the_lidar_mask_is_the_worlds_ray_casting(labels_dir, synth_dir, nusc):
    """Against the synthetic world's own lidar mask (pipelines/synth/nuscenes/occ3d.py's tracing of the real
    returns, not the injected noise) on the label grid: the same voxels but for the noise's rays."""
    from tacocc.geometry import pose_matrix
    from tacocc_prep.synth.nuscenes.occ3d import Occ3DLabeller

    sample = nusc.sample[2]
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    lidar_to_global = pose_matrix(nusc.get("ego_pose", sd["ego_pose_token"])) @ pose_matrix(
        nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    )
    sweeps, rec = [], sd
    for _ in range(4):  # the keyframe and the 3 sweeps before it
        name = rec["filename"].split("/")[-1]
        pts = np.fromfile(synth_dir / "nuscenes" / rec["filename"], np.float32).reshape(-1, 5)[:, :3]
        flags = np.load(synth_dir / "ground_truth" / "lidar" / f"{name}.npy")[:, 0]
        T = pose_matrix(nusc.get("ego_pose", rec["ego_pose_token"])) @ pose_matrix(
            nusc.get("calibrated_sensor", rec["calibrated_sensor_token"])
        )
        sweeps.append((T, pts[flags == 0].astype(np.float64)))
        if not rec["prev"]:
            break
        rec = nusc.get("sample_data", rec["prev"])
    world = Occ3DLabeller.__new__(Occ3DLabeller)
    world.grid = GRID
    truth = world.lidar_mask(lidar_to_global, sweeps)
    ours, camera = read_visibility(labels_dir / "samples" / (sd["filename"].split("/")[-1] + ".visibility.npz"))
    agree = (ours & truth).sum() / (ours | truth).sum()
    assert agree > 0.9 and (truth & ~ours).sum() < 0.01 * truth.sum()
    # the cameras see the occupied voxels near the ego and little of the grid's far corners
    labels = load_occupancy(labels_dir / "samples" / (sd["filename"].split("/")[-1] + ".npy"), GRID)
    near = np.zeros(GRID.shape, bool)
    near[80:120, 80:120] = True
    assert (camera & (labels > 0) & near).sum() > 0.5 * ((labels > 0) & near).sum()
    assert 0.02 < camera.mean() < 0.5


def test_a_killed_run_resumes_to_the_same_bytes(labels_dir, synth_dir, tmp_path):
    out = tmp_path / "occ"
    cmd = [
        sys.executable,
        "-m",
        "tacocc_prep.cli",
        "labels",
        "--dataroot",
        str(synth_dir / "nuscenes"),
        "--out",
        str(out),
        "--visibility",
        *FAST,
    ]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, env=env, cwd=Path(__file__).resolve().parents[3])
    first = out / "samples"
    deadline = time.time() + 300
    while time.time() < deadline and not (first.is_dir() and any(first.glob("*.npy"))):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # in the first scene: some of its files written, no record of it yet
    proc.wait()
    assert any(first.glob("*.npy")) and not (out / "labels_manifest.json").exists()
    assert (
        main(
            [
                "labels",
                "--dataroot",
                str(synth_dir / "nuscenes"),
                "--out",
                str(out),
                "--visibility",
                "--workers",
                "2",
                *FAST,
            ]
        )
        == 0
    )
    assert _files(out) == _files(labels_dir)
    again = json.loads((out / "labels_manifest.json").read_text())
    assert again["scenes"] == json.loads((labels_dir / "labels_manifest.json").read_text())["scenes"]
    # a third run finds everything finished, verified by checksum
    before = {p: p.stat().st_mtime_ns for p in (out / "samples").glob("*")}
    assert main(["labels", "--dataroot", str(synth_dir / "nuscenes"), "--out", str(out), "--visibility", *FAST]) == 0
    assert before == {p: p.stat().st_mtime_ns for p in (out / "samples").glob("*")}


def test_jobs_split_the_scenes_and_the_last_writes_the_manifest(synth_dir, tmp_path, capsys):
    out = tmp_path / "occ"
    base = ["labels", "--dataroot", str(synth_dir / "nuscenes"), "--out", str(out), "--num-shards", "2", "--no-mesh"]
    assert main([*base, "--shard-index", "1", "--no-progress"]) == 0
    assert "other jobs' scenes are not finished" in capsys.readouterr().out
    assert len(list((out / "samples").glob("*.npy"))) == 3 and not (out / "labels_manifest.json").exists()
    assert main([*base, "--shard-index", "0", "--quiet"]) == 0
    assert capsys.readouterr().out == ""  # --quiet: no summary
    assert json.loads((out / "labels_manifest.json").read_text())["counts"]["labels"] == 6


def _copy_dataroot(synth_dir: Path, dst: Path) -> Path:
    """The tables, lidar, lidarseg and maps of the synthetic dataroot (not the images)."""
    src = synth_dir / "nuscenes"
    for sub in ("v1.0-trainval", "samples/LIDAR_TOP", "sweeps/LIDAR_TOP", "lidarseg", "maps"):
        shutil.copytree(src / sub, dst / sub)
    return dst


def test_a_missing_or_wrong_lidarseg_file_is_named_or_skipped(synth_dir, tmp_path, capsys):
    root = _copy_dataroot(synth_dir, tmp_path / "nuscenes")
    segs = sorted((root / "lidarseg" / "v1.0-trainval").glob("*.bin"))
    segs[0].unlink()
    args = ["labels", "--dataroot", str(root), "--out", str(tmp_path / "occ"), "--no-mesh", "--quiet"]
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert str(segs[0]) in err[0] and "lidarseg file not found" in err[0]
    assert main([*args, "--on-error", "skip"]) == 0
    manifest = json.loads((tmp_path / "occ" / "labels_manifest.json").read_text())
    assert manifest["counts"] == {"scenes": 2, "labels": 5, "skipped": 1}
    skipped = [s for scene in manifest["scenes"].values() for s in scene["skipped"]]
    assert str(segs[0]) in skipped[0]["reason"]

    np.zeros(7, np.uint8).tofile(segs[0])  # back, but the wrong length
    assert main([*args, "--out", str(tmp_path / "occ2")]) == 1
    err = capsys.readouterr().err
    assert str(segs[0]) in err and "7 labels for" in err


def test_a_dataroot_without_lidarseg_is_an_error(synth_dir, tmp_path, capsys):
    root = _copy_dataroot(synth_dir, tmp_path / "nuscenes")
    (root / "v1.0-trainval" / "lidarseg.json").unlink()
    assert main(["labels", "--dataroot", str(root), "--out", str(tmp_path / "occ"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "lidarseg.json" in err and "nuScenes-lidarseg" in err


def test_arguments(synth_dir, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["labels", "--help"])
    assert exc.value.code == 0 and "--visibility" in capsys.readouterr().out
    for bad, says in (
        (["--sweeps", "x"], "--sweeps"),
        (["--shard-index", "2", "--num-shards", "2"], "--shard-index"),
        (["--box-scale", "0"], "box_scale"),
    ):
        with pytest.raises(SystemExit) as exc:
            main(["labels", "--dataroot", str(synth_dir / "nuscenes"), "--out", str(tmp_path), *bad])
        assert exc.value.code == 2 and says in capsys.readouterr().err
