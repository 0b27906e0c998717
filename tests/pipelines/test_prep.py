"""`tacocc-prep nuscenes` on the synthetic world: the cache it writes, bad inputs, kill and resume."""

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
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tacocc.cache.dataset import CacheDataset
from tacocc.errors import DataError
from tacocc.grid import nuscenes_occ_grid
from tacocc.occupancy import label_path, load_occupancy
from tacocc.presets import PRESETS

GRID = nuscenes_occ_grid()


def zstd_compress(data: bytes) -> bytes:
    return pa.compress(data, codec="zstd", asbytes=True)


def prep_args(synth_dir: Path, out: Path, *extra: str):
    return [
        "nuscenes",
        "--dataroot",
        str(synth_dir / "nuscenes"),
        "--occ-root",
        str(synth_dir / "occupancy"),
        "--out",
        str(out),
        "--quiet",
        *extra,
    ]


def run_cli(args) -> int:
    from tacocc_prep.cli import main

    return main(args)


def digest(cache: Path) -> dict:
    import hashlib

    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(cache.iterdir())
        if p.is_file() and not p.name.startswith(".")
    }


@pytest.fixture(scope="module")
def cache(synth_cache) -> Path:
    return synth_cache  # tests/conftest.py: the tiny preset, 4 samples per shard


def test_manifest_counts_and_records_the_build(cache):
    m = json.loads((cache / "manifest.json").read_text())
    assert m["counts"]["written"] == 6 and m["counts"]["skipped"] == 0
    assert m["counts"]["by_split"] == {"train": 3, "val": 3}
    assert [s["samples"] for s in m["shards"]] == [4, 2]
    assert m["config"]["image_width"] == 256 and m["versions"]["numpy"]
    assert m["config"]["preset"] == "tiny"  # the cache records the preset it was built for
    for s in m["shards"]:
        assert len(s["sha256"]) == 64 and (cache / s["file"]).stat().st_size == s["bytes"]


def test_shards_are_zstd_with_small_row_groups(cache):
    """zstd on every column but the JPEG and PNG bytes, which are entropy-coded already: zstd would
    make them under 5% smaller (the small fixture's repeated JPEG headers; measured 3.9%)."""
    pf = pq.ParquetFile(cache / "shard-00000.parquet")
    assert pf.metadata.num_rows == 4 and pf.metadata.num_row_groups == 2
    codecs = {
        pf.metadata.schema.column(i).path.split(".")[0]: pf.metadata.row_group(0).column(i).compression
        for i in range(pf.metadata.num_columns)
    }
    assert codecs["sample_token"] == codecs["points"] == codecs["labels"] == "ZSTD"
    assert codecs["images"] == codecs["sky_masks"] == "UNCOMPRESSED"
    images = [i for i in range(pf.metadata.num_columns) if pf.metadata.schema.column(i).path.startswith("images.")][0]
    column = pf.metadata.row_group(0).column(images)
    raw = b"".join(b for row in pf.read_row_group(0, columns=["images"]).column("images").to_pylist() for b in row)
    assert len(zstd_compress(raw)) > 0.95 * len(raw)  # what zstd would have saved
    assert column.total_compressed_size >= len(raw)


def test_dataset_rows_match_the_sources(cache, synth_dir, nusc):
    ds = CacheDataset(cache)
    assert len(ds) == 6 and len(CacheDataset(cache, split="val")) == 3
    s = ds[4]
    sample = nusc.get("sample", s["sample_token"])
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    # labels: exactly the label file, noise (file label 0) as 255
    expected = load_occupancy(label_path(synth_dir / "occupancy", lidar["filename"]), GRID)
    assert np.array_equal(s["labels"], expected)
    assert s["label_counts"].sum() == GRID.num_voxels
    # images and masks at the tiny preset size, six cameras in the nuScenes order
    assert s["images"].shape == (6, 144, 256, 3) and s["sky_masks"].shape == (6, 144, 256)
    assert s["camera_names"][0] == "CAM_FRONT"
    # points: inside the grid, 5 columns, time lags of the keyframe and up to 9 earlier files
    pts = s["points"]
    assert pts.shape[1] == 5 and GRID.contains_points(pts).all()
    lags_cs = set(np.round(np.unique(pts[:, 4]) * 100).astype(int).tolist())  # centiseconds
    assert lags_cs <= {0, 5, 10, 15, 50, 55, 60, 65, 100, 105} and 0 in lags_cs and len(lags_cs) > 4
    # voxels: every point on the tiny preset's lidar grid (the same range) counts, no cap
    assert s["voxel_grid"] == PRESETS["tiny"].lidar_grid
    assert s["voxel_counts"].sum() == len(pts) and len(s["voxel_coords"]) == s["voxel_counts"].shape[0]
    assert s["voxel_features"].shape == (len(s["voxel_coords"]), 8)


def test_lidar_to_image_agrees_with_the_devkit(cache, nusc):
    """A box centre in the lidar frame (from the devkit), projected with the cache's matrix, lands where
    the devkit projects it in the full image, scaled and cropped as the preset says."""
    from nuscenes.utils.geometry_utils import view_points

    ds = CacheDataset(cache)
    s = ds[0]
    sample = nusc.get("sample", s["sample_token"])
    _, lidar_boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    cam_token = sample["data"]["CAM_FRONT"]
    _, cam_boxes, K = nusc.get_sample_data(cam_token)
    cam = nusc.get("sample_data", cam_token)
    scale = 256 / cam["width"]
    crop_top = round(cam["height"] * scale) - 144
    by_token = {b.token: b for b in cam_boxes}
    checked = 0
    for b in lidar_boxes:
        if b.token not in by_token or by_token[b.token].center[2] < 2.0:
            continue
        uv_full = view_points(by_token[b.token].center[:, None], K, normalize=True)[:2, 0]
        p = s["lidar_to_image"][0] @ np.r_[b.center, 1.0]
        uv = p[:2] / p[2]
        assert np.allclose(uv, [uv_full[0] * scale, uv_full[1] * scale - crop_top], atol=0.05)
        checked += 1
    assert checked >= 1


def test_dataset_reads_one_row_group_at_a_time(cache, monkeypatch):
    calls = []
    orig = pq.ParquetFile.read_row_group

    def spy(self, i, *a, **k):
        calls.append(i)
        return orig(self, i, *a, **k)

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", spy)
    ds = CacheDataset(cache)
    ds[0], ds[1], ds[2]
    assert calls == [0, 1]  # rows 0 and 1 share a row group; row 2 opens the next


def test_rerun_reuses_verified_shards_and_rebuilds_a_damaged_one(cache, synth_dir, tmp_path):
    copy = tmp_path / "c"
    shutil.copytree(cache, copy)
    before = digest(copy)
    assert run_cli(prep_args(synth_dir, copy, "--samples-per-shard", "4")) == 0
    assert digest(copy) == before
    shard = copy / "shard-00001.parquet"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    assert run_cli(prep_args(synth_dir, copy, "--samples-per-shard", "4")) == 0
    assert digest(copy) == before


def test_a_different_config_for_the_same_cache_is_refused(cache, synth_dir, tmp_path, capsys):
    copy = tmp_path / "c"
    shutil.copytree(cache, copy)
    assert run_cli(prep_args(synth_dir, copy, "--samples-per-shard", "4", "--image-size", "128x72")) == 1
    err = capsys.readouterr().err
    assert "plan.json" in err and "config" in err


def test_split_into_jobs_merges_into_the_same_cache(cache, synth_dir, tmp_path):
    out = tmp_path / "jobs"
    assert (
        run_cli(prep_args(synth_dir, out, "--samples-per-shard", "4", "--num-shards", "2", "--shard-index", "1")) == 0
    )
    assert not (out / "manifest.json").exists()
    with pytest.raises(DataError, match="no manifest"):
        CacheDataset(out)
    assert (
        run_cli(prep_args(synth_dir, out, "--samples-per-shard", "4", "--num-shards", "2", "--shard-index", "0")) == 0
    )
    assert digest(out) == digest(cache)


def test_kill_and_resume_gives_the_bytes_of_an_uninterrupted_run(synth_dir, tmp_path):
    """kill -9 in the middle of a run with 2 workers; the rerun (1 worker) finishes with the same bytes as
    an uninterrupted 1-worker run, and the killed cache is never taken for a finished one."""
    args = prep_args(synth_dir, tmp_path / "killed", "--samples-per-shard", "1", "--workers", "2")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tacocc_prep.cli", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 120
    while time.time() < deadline and not list((tmp_path / "killed").glob("shard-*.json")):
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)  # right after the first shard: five more were still to come
    proc.wait()
    killed = tmp_path / "killed"
    assert 1 <= len(list(killed.glob("shard-*.json"))) < 6, "the run finished before it could be killed"
    with pytest.raises(DataError):
        CacheDataset(killed)
    assert run_cli(prep_args(synth_dir, killed, "--samples-per-shard", "1")) == 0
    assert run_cli(prep_args(synth_dir, tmp_path / "clean", "--samples-per-shard", "1")) == 0
    resumed, clean = digest(killed), digest(tmp_path / "clean")
    assert resumed == clean and len(clean) == 6 * 2 + 2


# --- bad input -------------------------------------------------------------------------------------
def _broken_copy(synth_dir: Path, tmp_path: Path) -> Path:
    """A copy of the dataset made of hard links (cheap); a file to damage must be unlinked first."""
    root = tmp_path / "broken"
    shutil.copytree(synth_dir, root, copy_function=os.link)
    return root


def _val_files(root: Path):
    tables = root / "nuscenes" / "v1.0-trainval"
    data = json.loads((tables / "sample_data.json").read_text())
    scenes = {s["token"]: s["name"] for s in json.loads((tables / "scene.json").read_text())}
    samples = {s["token"]: scenes[s["scene_token"]] for s in json.loads((tables / "sample.json").read_text())}
    return [d for d in data if samples[d["sample_token"]] == "scene-0002"]


def _replace(path: Path, content: bytes) -> None:
    path.unlink()
    path.write_bytes(content)


def _keyframe(files, channel):
    # the scene's last keyframe: no later sample reads its lidar file as a sweep
    return sorted(
        (d for d in files if d["is_key_frame"] and f"/{channel}/" in d["filename"]), key=lambda d: d["timestamp"]
    )[-1]


CASES = {
    "missing pcd": lambda root, f: (root / "nuscenes" / _keyframe(f, "LIDAR_TOP")["filename"]).unlink(),
    "truncated pcd": lambda root, f: _replace(
        root / "nuscenes" / _keyframe(f, "LIDAR_TOP")["filename"],
        (root / "nuscenes" / _keyframe(f, "LIDAR_TOP")["filename"]).read_bytes()[:-7],
    ),
    "four-column pcd": lambda root, f: _replace(
        root / "nuscenes" / _keyframe(f, "LIDAR_TOP")["filename"], np.zeros((33, 4), "<f4").tobytes()
    ),
    # the trap the devkit falls into: the real points with 4 columns, as many that the size divides by 20
    "four-column aligned pcd": lambda root, f: _replace(
        root / "nuscenes" / _keyframe(f, "LIDAR_TOP")["filename"],
        _four_columns(root / "nuscenes" / _keyframe(f, "LIDAR_TOP")["filename"]),
    ),
    "corrupt jpeg": lambda root, f: _replace(
        root / "nuscenes" / _keyframe(f, "CAM_BACK")["filename"], b"\xff\xd8 not really a jpeg"
    ),
    "missing jpeg": lambda root, f: (root / "nuscenes" / _keyframe(f, "CAM_FRONT_LEFT")["filename"]).unlink(),
    "missing label": lambda root, f: label_path(root / "occupancy", _keyframe(f, "LIDAR_TOP")["filename"]).unlink(),
    "malformed label": lambda root, f: _replace(
        label_path(root / "occupancy", _keyframe(f, "LIDAR_TOP")["filename"]), b"garbage"
    ),
    "label outside grid": lambda root, f: _replace_label(
        label_path(root / "occupancy", _keyframe(f, "LIDAR_TOP")["filename"]),
        np.array([[3, 4, 5, 4], [200, 0, 0, 4]], np.uint8),
    ),
}
EXPECTED = {
    "missing pcd": "lidar file is missing",
    "truncated pcd": "not a multiple of 20",
    "four-column pcd": "not a multiple of 20",
    "four-column aligned pcd": "or not 5 columns",
    "corrupt jpeg": "corrupt or unreadable image",
    "missing jpeg": "image file not found",
    "missing label": "label file not found",
    "malformed label": "cannot read label file",
    "label outside grid": "outside the grid",
}


def _four_columns(path: Path) -> bytes:
    points = np.fromfile(path, dtype="<f4").reshape(-1, 5)[:, :4]
    points = points[: len(points) // 5 * 5]  # 16 bytes a point, 5 points a multiple of 20 bytes
    assert points.nbytes % 20 == 0 and len(points) > 1000
    return points.astype("<f4").tobytes()


def test_truncated_table_is_named(synth_dir, tmp_path, capsys):
    """A table the devkit cannot parse stops the run with one line naming the file (the devkit's own
    error names only a position)."""
    root = _broken_copy(synth_dir, tmp_path)
    table = root / "nuscenes" / "v1.0-trainval" / "sample_data.json"
    _replace(table, table.read_bytes()[: table.stat().st_size // 2])
    args = [
        "nuscenes",
        "--dataroot",
        str(root / "nuscenes"),
        "--occ-root",
        str(root / "occupancy"),
        "--quiet",
        "--out",
        str(tmp_path / "out"),
    ]
    assert run_cli(args) == 1
    err = capsys.readouterr().err.strip().splitlines()[0]
    assert err.startswith(f"tacocc-prep nuscenes: error: {table}: not valid JSON"), err
    assert "truncated or damaged" in err


def _replace_label(path: Path, rows: np.ndarray) -> None:
    import io

    buf = io.BytesIO()
    np.save(buf, rows)
    _replace(path, buf.getvalue())


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_named_and_skippable(case, synth_dir, tmp_path, capsys):
    root = _broken_copy(synth_dir, tmp_path)
    files = _val_files(root)
    key = _keyframe(files, "LIDAR_TOP")
    CASES[case](root, files)
    token = key["sample_token"]
    base = [
        "nuscenes",
        "--dataroot",
        str(root / "nuscenes"),
        "--occ-root",
        str(root / "occupancy"),
        "--split",
        "val",
        "--quiet",
        "--samples-per-shard",
        "1",
    ]
    # default: stop with a non-zero exit and one line naming the file and the sample; keep what was finished
    assert run_cli([*base, "--out", str(tmp_path / "stop")]) == 1
    err = capsys.readouterr().err.strip().splitlines()[0]
    assert EXPECTED[case] in err and token in err and str(root) in err
    assert (tmp_path / "stop" / "shard-00001.json").is_file()  # the samples before the bad one
    # --on-error skip: the rest is written, the bad sample is recorded in the manifest
    assert run_cli([*base, "--out", str(tmp_path / "skip"), "--on-error", "skip"]) == 0
    m = json.loads((tmp_path / "skip" / "manifest.json").read_text())
    assert m["counts"]["written"] == 2 and m["counts"]["skipped"] == 1
    assert m["skipped"][0]["token"] == token and EXPECTED[case] in m["skipped"][0]["reason"]
    assert len(CacheDataset(tmp_path / "skip")) == 2


def test_bad_input_with_two_workers(synth_dir, tmp_path, capsys):
    """Workers build whole shards; a bad sample still stops the run (or is skipped) the same way."""
    root = _broken_copy(synth_dir, tmp_path)
    files = _val_files(root)
    token = _keyframe(files, "LIDAR_TOP")["sample_token"]
    CASES["truncated pcd"](root, files)
    base = [
        "nuscenes",
        "--dataroot",
        str(root / "nuscenes"),
        "--occ-root",
        str(root / "occupancy"),
        "--split",
        "val",
        "--quiet",
        "--samples-per-shard",
        "1",
        "--workers",
        "2",
    ]
    assert run_cli([*base, "--out", str(tmp_path / "stop")]) == 1
    err = capsys.readouterr().err.strip().splitlines()[0]
    assert "not a multiple of 20" in err and token in err
    assert not (tmp_path / "stop" / "shard-00002.json").exists() and not (tmp_path / "stop" / "manifest.json").exists()
    assert run_cli([*base, "--out", str(tmp_path / "skip"), "--on-error", "skip"]) == 0
    m = json.loads((tmp_path / "skip" / "manifest.json").read_text())
    assert m["counts"]["written"] == 2 and [s["token"] for s in m["skipped"]] == [token]
    # the same bytes as one worker
    assert run_cli([*base[:-2], "--out", str(tmp_path / "one"), "--on-error", "skip"]) == 0
    assert digest(tmp_path / "skip") == digest(tmp_path / "one")


def test_bad_arguments(synth_dir, tmp_path, capsys):
    with pytest.raises(SystemExit):
        run_cli(prep_args(synth_dir, tmp_path / "x", "--shard-index", "2", "--num-shards", "2"))
    assert "--shard-index must be in 0..1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        run_cli(
            [
                "nuscenes",
                "--dataroot",
                str(tmp_path / "nope"),
                "--occ-root",
                str(tmp_path),
                "--out",
                str(tmp_path / "x"),
            ]
        )
    assert "not a directory" in capsys.readouterr().err
    assert run_cli(prep_args(synth_dir, tmp_path / "x", "--split", "test")) == 1
    assert "no split 'test'" in capsys.readouterr().err


def test_reduced_jpeg_decoding_keeps_the_geometry(synth_dir, nusc, monkeypatch):
    """A target at 1/4 of the file's size is decoded at 1/4 scale (libjpeg's scaled IDCT): the same
    intrinsics and matrices as a full decode and area resize, and nearly the same pixels."""
    from dataclasses import replace

    import tacocc_prep.prep as prep
    from tacocc_prep.cameras import decode_factor
    from tacocc_prep.nuscenes_reader import build_tasks, read_splits
    from tacocc_prep.prep_config import tiny

    assert decode_factor(1600, 900, 256, 144) == 4 and decode_factor(1600, 900, 400, 225) == 4
    assert decode_factor(1600, 900, 800, 450) == 2 and decode_factor(1241, 376, 384, 112) == 1
    assert decode_factor(320, 180, 256, 144) == 1 and decode_factor(320, 180, 80, 44) == 4
    dataroot = synth_dir / "nuscenes"
    task = build_tasks(nusc, read_splits(dataroot, "v1.0-trainval"), ["val"], synth_dir / "occupancy", 1)[0]
    cfg = replace(tiny(), image_width=80, image_height=44)
    fast = prep.process_sample(task, cfg)
    monkeypatch.setattr(prep, "decode_factor", lambda *a: 1)
    full = prep.process_sample(task, cfg)
    for key in ("intrinsics", "lidar_to_camera", "lidar_to_image"):
        assert fast[key] == full[key], key
    from tacocc.cache.codec import decode_jpeg

    a, b = (np.stack([decode_jpeg(x) for x in r["images"]]).astype(float) for r in (fast, full))
    assert a.shape == (6, 44, 80, 3) and np.abs(a - b).mean() < 4.0
