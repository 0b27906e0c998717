"""The SurroundOcc label source over tiny nuScenes-like tables."""

from __future__ import annotations

import json

import numpy as np
import pytest
from eval_testdata import VERSION, write_tiny_nuscenes

from tacocc.errors import DataError
from tacocc.grid import GridSpec
from tacocc_eval.labels import LabelSource, NuScenesOccLabels, keyframes

GRID = GridSpec((0.0, 0.0, 0.0, 4.0, 4.0, 2.0), (1.0, 1.0, 1.0))  # 4 x 4 x 2


def _frame(value: int) -> np.ndarray:
    v = np.zeros(GRID.shape, dtype=np.uint8)
    v[0, 0, 0] = value
    v[3, 3, 1] = 255
    return v


def _world(tmp_path, splits=None):
    scenes = {"scene-b": [_frame(1), _frame(2)], "scene-a": [_frame(3)], "scene-c": [_frame(4)]}
    return write_tiny_nuscenes(tmp_path, scenes, splits or {"val": ["scene-b", "scene-a"], "train": ["scene-c"]})


def test_tokens_in_split_order_then_time_and_labels(tmp_path):
    w = _world(tmp_path)
    src = NuScenesOccLabels(w.occ_root, w.dataroot, VERSION, "val", GRID)
    assert isinstance(src, LabelSource)
    assert src.tokens() == w.tokens and len(w.tokens) == 3  # scene-b's two frames, then scene-a
    for t in w.tokens:
        np.testing.assert_array_equal(src.labels(t), w.labels[t])
        assert src.scene(t) == w.scene_of[t]
        assert src.label_file(t).name == w.lidar_file[t] + ".npy"
    assert src.labels(w.tokens[0])[3, 3, 1] == 255  # the file's noise label comes back as ignore
    assert "val" in src.description and "3 samples" in src.description


def test_split_all_needs_no_splits_file(tmp_path):
    w = _world(tmp_path)
    (w.dataroot / VERSION / "splits.json").unlink()
    rows = keyframes(w.dataroot, VERSION, "all")
    assert len(rows) == 4 and {r[1] for r in rows} == {"scene-a", "scene-b", "scene-c"}
    with pytest.raises(DataError, match="splits.json.*create_splits_scenes"):
        keyframes(w.dataroot, VERSION, "val")


def test_unknown_split_and_unknown_scene(tmp_path):
    w = _world(tmp_path, {"val": ["scene-a", "scene-zzz"]})
    with pytest.raises(DataError, match="scene-zzz"):
        keyframes(w.dataroot, VERSION, "val")
    with pytest.raises(DataError, match="split 'test' not in"):
        keyframes(w.dataroot, VERSION, "test")


def test_sample_without_lidar_keyframe(tmp_path):
    w = _world(tmp_path)
    path = w.dataroot / VERSION / "sample_data.json"
    rows = [
        r
        for r in json.loads(path.read_text())
        if not r["filename"].startswith("samples/LIDAR_TOP/") or r["sample_token"] != w.tokens[1]
    ]
    path.write_text(json.dumps(rows))
    with pytest.raises(DataError, match="no LIDAR_TOP keyframe") as info:
        keyframes(w.dataroot, VERSION, "val")
    assert w.tokens[1] in str(info.value) and "sample_data.json" in str(info.value)


def test_missing_table_and_missing_label_file(tmp_path):
    w = _world(tmp_path)
    label = w.occ_root / "samples" / (w.lidar_file[w.tokens[2]] + ".npy")
    label.unlink()
    with pytest.raises(DataError, match="label file not found.*1 of 3") as info:
        NuScenesOccLabels(w.occ_root, w.dataroot, VERSION, "val", GRID)
    assert str(label) in str(info.value)
    (w.dataroot / VERSION / "sample.json").unlink()
    with pytest.raises(DataError, match="sample.json"):
        keyframes(w.dataroot, VERSION, "val")
