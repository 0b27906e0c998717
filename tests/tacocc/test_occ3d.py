"""The Occ3D-nuScenes file format: labels.npz, the class orders, annotations.json, prediction files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tacocc.errors import DataError
from tacocc.grid import occ3d_grid
from tacocc.labelsets import OCC3D
from tacocc.occ3d import (
    CHALLENGE_CLASS_NAMES,
    FREE,
    GRID_SHAPE,
    from_challenge,
    labels_path,
    read_annotations,
    read_labels,
    read_occ3d_prediction,
    resolve_root,
    scan_gts,
    to_challenge,
    write_labels,
)
from tacocc.predictions import write_prediction


def _volume(value=FREE, dtype=np.uint8):
    return np.full(GRID_SHAPE, value, dtype)


def _write_npz(path, **arrays):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def test_the_grid_and_the_label_set():
    g = occ3d_grid()
    assert g.shape == (200, 200, 16) and g.pc_range == (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
    # voxel (0, 0, 0) covers [-40, -39.6) x [-40, -39.6) x [-1, -0.6); the ego origin is in (100, 100, 2)
    assert g.world_to_index(np.array([[0.0, 0.0, 0.0]])).tolist() == [[100, 100, 2]]
    assert OCC3D.frame == "ego" and OCC3D.num_classes == 18
    # tacocc's order: free first, the challenge's 1..16 unchanged, others last; the table in the challenge's order
    assert OCC3D.class_names[0] == "empty" and OCC3D.class_names[17] == "others"
    assert OCC3D.class_names[1:17] == CHALLENGE_CLASS_NAMES[1:17]
    assert OCC3D.table_order[0] == "others" and OCC3D.table_indices[:3] == (17, 1, 2)


def test_class_orders_swap_free_and_others():
    challenge = np.arange(18, dtype=np.uint8)
    ours = from_challenge(challenge)
    assert ours[0] == 17 and ours[17] == 0 and ours[1:17].tolist() == list(range(1, 17))
    assert np.array_equal(to_challenge(ours), challenge)
    assert to_challenge(np.array([255], np.uint8)).tolist() == [255]  # ignore stays ignore


def test_labels_round_trip_and_reproducible_bytes(tmp_path):
    sem = _volume()
    sem[1, 2, 3] = 4
    lidar, camera = np.zeros(GRID_SHAPE, bool), np.zeros(GRID_SHAPE, bool)
    lidar[1, 2, :5] = True
    camera[1, 2, 3] = True
    a = write_labels(tmp_path / "a" / "labels.npz", sem, lidar, camera)
    b = write_labels(tmp_path / "b" / "labels.npz", sem, lidar, camera)
    assert a.read_bytes() == b.read_bytes()
    with np.load(a) as npz:  # the release's format: three uint8 arrays
        assert sorted(npz.files) == ["mask_camera", "mask_lidar", "semantics"]
        assert all(npz[k].dtype == np.uint8 for k in npz.files)
    frame = read_labels(a)
    assert frame.semantics[1, 2, 3] == 4 and frame.mask_lidar.sum() == 5 and frame.mask_camera.sum() == 1
    assert frame.mask("camera") is frame.mask_camera and frame.mask("none") is None


@pytest.mark.parametrize(
    "arrays, message",
    [
        ({"semantics": _volume(), "mask_lidar": _volume(1)}, "missing array 'mask_camera'"),
        (
            {"semantics": np.full((200, 200, 15), 17, np.uint8), "mask_lidar": _volume(1), "mask_camera": _volume(1)},
            "semantics has shape (200, 200, 15), Occ3D-nuScenes voxels are (200, 200, 16)",
        ),
        (
            {"semantics": _volume(dtype=np.int64), "mask_lidar": _volume(1), "mask_camera": _volume(1)},
            "semantics must be uint8, got int64",
        ),
        ({"semantics": _volume(18), "mask_lidar": _volume(1), "mask_camera": _volume(1)}, "semantics must be 0..17"),
        (
            {"semantics": _volume(), "mask_lidar": _volume(1), "mask_camera": _volume(2)},
            "mask_camera must hold only 0 and 1",
        ),
        (
            {"semantics": _volume(), "mask_lidar": np.ones((200, 200), np.uint8), "mask_camera": _volume(1)},
            "mask_lidar has shape (200, 200)",
        ),
    ],
)
def test_bad_labels_are_one_line_naming_the_file(tmp_path, arrays, message):
    path = _write_npz(tmp_path / "gts" / "scene-0001" / "tok" / "labels.npz", **arrays)
    with pytest.raises(DataError) as err:
        read_labels(path, "tok")
    text = str(err.value)
    assert message in text and str(path) in text and "\n" not in text and "(sample tok)" in text


def test_missing_or_corrupt_labels(tmp_path):
    with pytest.raises(DataError, match="no Occ3D labels for this sample"):
        read_labels(tmp_path / "nope" / "labels.npz")
    bad = tmp_path / "labels.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(DataError, match="cannot read labels"):
        read_labels(bad)


def test_annotations_and_folders(tmp_path):
    root = tmp_path / "occ3d"
    for scene, tokens in (("scene-0001", ["b", "a"]), ("scene-0002", ["c"])):
        for t in tokens:
            write_labels(labels_path(root, scene, t), _volume(), _volume(1), _volume(1))
    assert scan_gts(root) == {"scene-0001": ["a", "b"], "scene-0002": ["c"]}
    assert resolve_root(root / "gts") == root and resolve_root(root) == root
    with pytest.raises(DataError, match="no gts/ folder"):
        resolve_root(tmp_path)
    assert read_annotations(root) is None
    (root / "annotations.json").write_text(
        json.dumps(
            {
                "train_split": ["scene-0001"],
                "val_split": ["scene-0002"],
                "scene_infos": {"scene-0001": {"b": {}, "a": {}}, "scene-0002": {"c": {}}},
            }
        )
    )
    ann = read_annotations(root)
    assert ann["splits"] == {"train": ["scene-0001"], "val": ["scene-0002"]}
    assert ann["scenes"]["scene-0001"] == ["b", "a"]  # the file's (time) order, not the folders' names
    (root / "annotations.json").write_text(json.dumps({"val_split": "scene-0002"}))
    with pytest.raises(DataError, match="val_split must be a list of scene names"):
        read_annotations(root)


def test_predictions_in_the_challenges_format_and_ours(tmp_path):
    sem = _volume()
    sem[0, 0, 0], sem[0, 0, 1] = 0, 4  # others, car
    # the challenge toolkit's format_results: np.savez_compressed(path, pred) -> one unnamed array arr_0
    np.savez_compressed(tmp_path / "t1.npz", sem)
    np.savez_compressed(tmp_path / "t2.npz", semantics=sem.astype(np.int64))
    ours = write_prediction(tmp_path / "p", "t3", from_challenge(sem), num_classes=18)
    for path in (tmp_path / "t1.npz", tmp_path / "t2.npz", ours):
        p = read_occ3d_prediction(path)
        assert (
            p.labels.dtype == np.uint8 and p.labels[0, 0, 0] == 17 and p.labels[0, 0, 1] == 4 and p.labels[5, 5, 5] == 0
        )
    assert read_occ3d_prediction(tmp_path / "t1.npz").token == "t1"


@pytest.mark.parametrize(
    "arrays, message",
    [
        (
            {"semantics": np.zeros((200, 200, 8), np.uint8)},
            "semantics have shape (200, 200, 8), the grid is (200, 200, 16)",
        ),
        ({"semantics": _volume(18)}, "semantics must be 0..17"),
        ({"semantics": np.zeros(GRID_SHAPE, np.float32)}, "semantics must be integers"),
        ({"occupancy": _volume()}, "neither an Occ3D prediction"),
    ],
)
def test_bad_predictions(tmp_path, arrays, message):
    path = _write_npz(tmp_path / "tok.npz", **arrays)
    with pytest.raises(DataError) as err:
        read_occ3d_prediction(path)
    assert message in str(err.value) and str(path) in str(err.value)
