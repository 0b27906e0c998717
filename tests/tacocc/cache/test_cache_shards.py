"""Shards: atomic writes, sidecars that certify them, manifests derived from sidecars."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tacocc.cache.codec import encode_array, encode_columns, encode_jpeg, encode_mask
from tacocc.cache.dataset import CacheDataset
from tacocc.cache.manifest import merge_manifest, read_manifest, write_plan
from tacocc.cache.shards import Skipped, file_sha256, finished_shard, open_shard, write_shard
from tacocc.errors import DataError


def _row(token: str, split: str = "train", n_points: int = 5):
    pts = np.arange(n_points * 5, dtype=np.float32).reshape(n_points, 5)
    img = np.full((8, 16, 3), 100, np.uint8)
    labels = np.array([[1, 2, 3, 4], [0, 0, 0, 255]], np.uint16)
    return {
        "sample_token": token,
        "scene_token": "s",
        "scene_name": "scene-0001",
        "split": split,
        "labelset": "nuscenes",
        "timestamp": 1,
        "points": encode_columns(pts, "<f4"),
        "num_points": n_points,
        "voxel_coords": encode_columns(np.array([[3, 1, 2]]), "<u2"),
        "voxel_counts": encode_array(np.array([7]), "<i4"),
        "voxel_features": encode_columns(np.arange(8, dtype=np.float32)[None], "<f4"),
        "num_voxels": 1,
        "camera_names": ["CAM_FRONT"],
        "images": [encode_jpeg(img)],
        "sky_masks": [encode_mask(np.zeros((8, 16), bool))],
        "image_size": [8, 16],
        "intrinsics": encode_array(np.eye(3)[None], "<f4"),
        "lidar_to_camera": encode_array(np.eye(4)[None], "<f4"),
        "lidar_to_image": encode_array(np.eye(4)[None], "<f4"),
        "lidar_to_ego": encode_array(np.eye(4), "<f4"),
        "ego_to_global": encode_array(np.eye(4), "<f8"),
        "has_labels": True,
        "labels": encode_array(labels, "<u2"),
        "num_labels": 2,
        "label_shape": [4, 4, 4],
        "label_counts": [62, 0, 0, 0, 1] + [0] * 12 + [1],
        "small_target_objects": 0,
        "large_target_objects": 1,
        "target_scene": "large",
        "mask_lidar": b"",
        "mask_camera": b"",
    }


def _plan(cache, shards):
    write_plan(
        cache,
        {
            "config": {"a": 1},
            "versions": {},
            "source": {},
            "shards": shards,
            "token_split": {t: "train" for s in shards for t in s},
        },
    )


def test_write_verify_and_read_back(tmp_path):
    _plan(tmp_path, [["a", "b", "c"], ["d"]])
    rec = write_shard(tmp_path, 0, [_row("a"), _row("b"), _row("c")], [], row_group_size=2)
    assert rec.samples == 3 and finished_shard(tmp_path, 0) == rec
    assert open_shard(tmp_path / rec.file).metadata.num_row_groups == 2
    assert merge_manifest(tmp_path) is None  # shard 1 missing
    write_shard(tmp_path, 1, [_row("d")], [Skipped("e", "x.bin", "bad")], row_group_size=2)
    m = merge_manifest(tmp_path)
    assert m["counts"]["written"] == 4 and m["skipped"] == [
        {"token": "e", "file": "x.bin", "reason": "bad", "shard": 1}
    ]
    ds = CacheDataset(tmp_path)
    assert ds.tokens == ["a", "b", "c", "d"]
    s = ds[1]
    assert s["points"].shape == (5, 5) and s["labels"].shape == (4, 4, 4)
    assert np.array_equal(s["points"], np.arange(25, dtype=np.float32).reshape(5, 5)) and s["points"].flags.c_contiguous
    assert s["labels"][1, 2, 3] == 4 and s["labels"][0, 0, 0] == 255 and s["labels"].sum() == 259
    np.testing.assert_array_equal(s["voxel_coords"], [[3, 1, 2]])
    np.testing.assert_array_equal(s["voxel_counts"], [7])
    np.testing.assert_array_equal(s["voxel_features"], [np.arange(8)])
    assert s["voxel_grid"] is None  # this hand-made plan's config records no voxel grid


def test_a_damaged_or_uncertified_shard_is_not_finished(tmp_path):
    _plan(tmp_path, [["a"]])
    rec = write_shard(tmp_path, 0, [_row("a")], [], 1)
    path = tmp_path / rec.file
    data = bytearray(path.read_bytes())
    data[100] ^= 1
    path.write_bytes(bytes(data))
    assert finished_shard(tmp_path, 0) is None
    (tmp_path / "shard-00000.json").unlink()
    assert finished_shard(tmp_path, 0) is None


def test_no_temporary_file_is_left_behind(tmp_path):
    _plan(tmp_path, [["a"]])
    write_shard(tmp_path, 0, [_row("a")], [], 1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.json", "shard-00000.json", "shard-00000.parquet"]


def test_plan_must_not_change(tmp_path):
    _plan(tmp_path, [["a"]])
    _plan(tmp_path, [["a"]])  # the same plan again is fine
    with pytest.raises(DataError, match="different shards"):
        _plan(tmp_path, [["a", "b"]])


def test_unfinished_or_foreign_caches_are_clear_errors(tmp_path):
    with pytest.raises(DataError, match="no manifest"):
        read_manifest(tmp_path)
    _plan(tmp_path, [["a"]])
    with pytest.raises(DataError, match="prep has not finished"):
        CacheDataset(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format_version": 99}))
    with pytest.raises(DataError, match="format 99"):
        CacheDataset(tmp_path)


def test_a_format_4_cache_is_refused_with_the_command_that_rebuilds_it(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    old = {
        "format_version": 4,
        "labelset": "nuscenes",
        "config": {"preset": "paper", "labelset": "nuscenes"},
        "source": {"dataroot": "/data/nuscenes", "occ_root": "/data/surroundocc", "version": "v1.0-trainval"},
    }
    (cache / "manifest.json").write_text(json.dumps(old))
    with pytest.raises(DataError) as err:
        CacheDataset(cache)
    message = str(err.value)
    assert "cache format 4, this tacocc reads 5" in message and "manifest.json" in message
    assert message.endswith(
        f"rebuild it: tacocc-prep nuscenes --dataroot /data/nuscenes --occ-root /data/surroundocc "
        f"--preset paper --out {tmp_path / 'cache-v5'}"
    )
    assert "\n" not in message
    # an Occ3D cache and a SemanticKITTI one name their own sources
    (cache / "manifest.json").write_text(
        json.dumps(dict(old, labelset="occ3d", config={}, source={"dataroot": "/d", "occ3d_root": "/o"}))
    )
    with pytest.raises(DataError, match="tacocc-prep nuscenes --dataroot /d --occ3d-root /o --preset occ3d"):
        read_manifest(cache)
    (cache / "manifest.json").write_text(
        json.dumps(dict(old, labelset="semantickitti", config={"preset": "kitti"}, source={"root": "/k"}))
    )
    with pytest.raises(DataError, match="tacocc-prep semantickitti --kitti-root /k --preset kitti --out"):
        read_manifest(cache)


def test_split_filter(tmp_path):
    _plan(tmp_path, [["a", "b"]])
    write_shard(tmp_path, 0, [_row("a", "train"), _row("b", "val")], [], 1)
    merge_manifest(tmp_path)
    assert CacheDataset(tmp_path, split="val").tokens == ["b"]
    with pytest.raises(DataError, match="no samples of split 'test'"):
        CacheDataset(tmp_path, split="test")


def test_the_manifest_rehashes_every_shard_but_the_ones_just_written(tmp_path):
    _plan(tmp_path, [["a"]])
    rec = write_shard(tmp_path, 0, [_row("a")], [], 1)
    assert rec.sha256 == file_sha256(tmp_path / rec.file) and rec.bytes == (tmp_path / rec.file).stat().st_size
    data = bytearray((tmp_path / rec.file).read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, other bytes
    (tmp_path / rec.file).write_bytes(bytes(data))
    assert merge_manifest(tmp_path) is None  # re-hashed: refused
    assert merge_manifest(tmp_path, written={0})["counts"]["written"] == 1  # this process wrote it: size checked only
    (tmp_path / rec.file).write_bytes(bytes(data[:-1]))
    assert merge_manifest(tmp_path, written={0}) is None
