"""tacocc-eval with SemanticKITTI semantics, and tacocc-submit, on hand-counted cases."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from tacocc import semantickitti as kitti
from tacocc.predictions import write_prediction
from tacocc_eval.cli import main as eval_main
from tacocc_eval.submission import main as submit_main

CAR, ROAD = 1, 9
A, B, C, D, E = (0, 0, 0), (0, 0, 1), (1, 0, 0), (2, 0, 0), (3, 0, 0)


def _kitti_frame(root, seq="08", frame=0):
    """gt: A, B car; C road; D car but invalid; a voxel with raw 'outlier' (-> 255) at (4, 0, 0)."""
    vox = root / "sequences" / seq / "voxels"
    vox.mkdir(parents=True, exist_ok=True)
    raw = np.zeros(kitti.GRID_SHAPE, np.uint16)
    raw[A] = raw[B] = raw[D] = 10
    raw[C] = 40
    raw[4, 0, 0] = 1
    invalid = np.zeros(kitti.GRID_SHAPE, bool)
    invalid[D] = True
    kitti.write_raw_label(vox / f"{frame:06d}.label", raw)
    kitti.write_packed(vox / f"{frame:06d}.invalid", invalid)
    kitti.write_packed(vox / f"{frame:06d}.bin", raw != 0)


def _prediction(pred_dir, token="08_000000"):
    """pred: A car, B road, C road, D car (masked), E car (gt empty), (4,0,0) road (masked)."""
    lab = np.zeros(kitti.GRID_SHAPE, np.uint8)
    lab[A] = lab[D] = lab[E] = CAR
    lab[B] = lab[C] = lab[4, 0, 0] = ROAD
    write_prediction(pred_dir, token, lab, num_classes=20)
    return lab


def test_metric_by_hand(tmp_path, capsys):
    root = tmp_path / "kitti"
    _kitti_frame(root)
    _prediction(tmp_path / "pred")
    out = tmp_path / "eval"
    assert (
        eval_main(
            [
                "--pred",
                f"ours={tmp_path / 'pred'}",
                "--kitti-root",
                str(root),
                "--sequences",
                "08",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    doc = json.loads((out / "results.json").read_text())
    run = doc["runs"][0]["ranges"]
    assert list(run) == ["all"]  # no range windows for SemanticKITTI by default
    s = run["all"]
    # completion: gt occupied {A, B, C}, predicted {A, B, C, E} (D and (4,0,0) masked): 3 / 4
    assert s["IoU"] == pytest.approx(75.0)
    # car: gt {A, B}, pred {A, E} -> 1 / 3; road: gt {C}, pred {B, C} -> 1 / 2; the other 17 classes absent
    assert s["per_class"]["car"] == pytest.approx(100 / 3)
    assert s["per_class"]["road"] == pytest.approx(50.0)
    assert s["classes_with_iou"] == 2
    # the SSC benchmark's convention (the default): the 17 absent classes count 0 in a mean over all 19
    assert s["per_class"]["truck"] == 0.0
    assert s["mIoU"] == pytest.approx((100 / 3 + 50.0) / 19)
    notes = " ".join(doc["tables"]["per_class"]["notes"])
    assert "17 classes appear in neither labels nor predictions" in notes and "evaluate_completion.py" in notes
    # --absent-classes skip: the mean over the two classes that occur
    out2 = tmp_path / "eval_skip"
    assert (
        eval_main(
            [
                "--pred",
                f"ours={tmp_path / 'pred'}",
                "--kitti-root",
                str(root),
                "--sequences",
                "08",
                "--absent-classes",
                "skip",
                "--out",
                str(out2),
                "--quiet",
            ]
        )
        == 0
    )
    skip = json.loads((out2 / "results.json").read_text())["runs"][0]["ranges"]["all"]
    assert skip["mIoU"] == pytest.approx((100 / 3 + 50.0) / 2) and skip["per_class"]["truck"] is None
    # the per-class table follows Tab. 2's column order
    cols = doc["tables"]["per_class"]["columns"]
    assert cols[:6] == ["method", "source", "IoU (completion)", "mIoU", "road", "sidewalk"]
    assert cols[-1] == "traffic-sign" and len(cols) == 4 + 19


def official_completion_scores(pairs):
    """A literal transcription of semantic-kitti-api's evaluate_completion.py with auxiliary/np_ioueval.py:
    remapped labels and predictions, the eval mask (label 255 and .invalid out), np.add.at into
    conf[pred, gt], IoU = tp / (tp + fp + fn + 1e-15), mIoU = mean of classes 1..19, completion IoU
    = sum(conf[1:, 1:]) / (sum(conf) - conf[0, 0])."""
    conf = np.zeros((20, 20), np.int64)
    for pred, target, invalid in pairs:
        masks = np.ones_like(target, dtype=bool)
        masks[target == 255] = False
        masks[invalid == 1] = False
        x, y = pred[masks].reshape(-1), target[masks].reshape(-1)
        np.add.at(conf, tuple(np.stack((x, y), axis=0)), 1)
    tp = np.diag(conf)
    fp, fn = conf.sum(axis=1) - tp, conf.sum(axis=0) - tp
    iou = tp / (tp + fp + fn + 1e-15)
    return iou, iou[1:].mean(), np.sum(conf[1:, 1:]) / (np.sum(conf) - conf[0, 0])


def test_agrees_with_the_official_script_when_classes_are_absent(tmp_path):
    """Random frames in which 6 classes never occur: per class, mIoU and completion IoU as the official
    arithmetic gives them (absent classes 0 in the mean over 19)."""
    rng = np.random.default_rng(1)
    root, pred_dir, pairs = tmp_path / "kitti", tmp_path / "pred", []
    inv = kitti.inverse_lut()
    used = np.array([0, 1, 2, 3, 9, 10, 11, 13, 15, 16, 17, 18, 19, 255])  # no 4..8 (truck..motorcyclist), no 12, 14
    for frame in (0, 5):
        target = rng.choice(used, kitti.GRID_SHAPE).astype(np.uint8)
        pred = np.where(
            rng.random(kitti.GRID_SHAPE) < 0.6,
            np.where(target == 255, 0, target),
            rng.choice(used[:-1], kitti.GRID_SHAPE),
        ).astype(np.uint8)
        invalid = rng.random(kitti.GRID_SHAPE) < 0.1
        raw = np.where(target == 255, 1, inv[np.minimum(target, 19)]).astype(np.uint16)  # raw 1 (outlier) -> 255
        vox = root / "sequences" / "08" / "voxels"
        vox.mkdir(parents=True, exist_ok=True)
        kitti.write_raw_label(vox / f"{frame:06d}.label", raw)
        kitti.write_packed(vox / f"{frame:06d}.invalid", invalid)
        write_prediction(pred_dir, f"08_{frame:06d}", pred, num_classes=20)
        pairs.append((pred, target, invalid))
    iou, miou, completion = official_completion_scores(pairs)
    assert (iou[[4, 5, 6, 7, 8, 12, 14]] == 0).all()
    out = tmp_path / "e"
    assert (
        eval_main(
            ["--pred", str(pred_dir), "--kitti-root", str(root), "--sequences", "08", "--out", str(out), "--quiet"]
        )
        == 0
    )
    s = json.loads((out / "results.json").read_text())["runs"][0]["ranges"]["all"]
    assert s["mIoU"] == pytest.approx(100 * miou, abs=1e-9) and s["IoU"] == pytest.approx(100 * completion, abs=1e-9)
    for c, name in enumerate(kitti.class_names()[1:], 1):
        assert s["per_class"][name] == pytest.approx(100 * iou[c], abs=1e-9), name


def test_compare_published_kitti(tmp_path, capsys):
    root = tmp_path / "kitti"
    _kitti_frame(root)
    _prediction(tmp_path / "pred")
    assert (
        eval_main(
            [
                "--pred",
                f"ours={tmp_path / 'pred'}",
                "--kitti-root",
                str(root),
                "--sequences",
                "08",
                "--compare-published",
                "--out",
                str(tmp_path / "e"),
                "--figures",
                "--quiet",
            ]
        )
        == 0
    )
    doc = json.loads((tmp_path / "e" / "results.json").read_text())
    t = doc["tables"]["per_class"]
    rows = {r[0]: dict(zip(t["columns"], r)) for r in t["rows"]}
    assert rows["TACOcc (Ours)"]["source"] == "paper" and rows["MonoScene"]["road"] == 54.2
    assert "kfreq" not in doc["tables"] and "paper_components" not in doc["tables"]  # nuScenes-only tables
    assert (tmp_path / "e" / "figures" / "per_class_iou.png").is_file()


def test_wrong_grid_or_shape(tmp_path, capsys):
    root = tmp_path / "kitti"
    _kitti_frame(root)
    with pytest.raises(SystemExit):
        eval_main(["--pred", str(tmp_path / "p"), "--kitti-root", str(root), "--grid", "nuscenes"])
    with pytest.raises(SystemExit):
        eval_main(["--pred", str(tmp_path / "p"), "--kitti-root", str(root), "--mask", "camera"])
    assert "--mask applies to Occ3D labels" in capsys.readouterr().err
    write_prediction(tmp_path / "small", "08_000000", np.zeros((200, 200, 16), np.uint8), num_classes=17)
    assert (
        eval_main(["--pred", str(tmp_path / "small"), "--kitti-root", str(root), "--sequences", "08", "--quiet"]) == 1
    )
    assert "the grid is (256, 256, 32)" in capsys.readouterr().err


def test_submission_files(tmp_path, capsys):
    lab = _prediction(tmp_path / "pred", "11_000005")
    out = tmp_path / "sub"
    assert submit_main(["--pred", str(tmp_path / "pred"), "--out", str(out), "--zip", "--quiet"]) == 0
    path = out / "sequences" / "11" / "predictions" / "000005.label"
    assert path.stat().st_size == 256 * 256 * 32 * 2
    raw = np.fromfile(path, dtype="<u2").reshape(256, 256, 32)
    assert raw[A] == 10 and raw[B] == 40 and raw[E] == 10 and raw[5, 5, 5] == 0
    assert np.array_equal(kitti.remap_labels(raw), lab)  # the inverse map, read back through the official map
    with zipfile.ZipFile(tmp_path / "sub.zip") as zf:
        assert zf.namelist() == ["sequences/11/predictions/000005.label"]


def test_submission_checks_coverage(tmp_path, capsys):
    root = tmp_path / "kitti"
    _kitti_frame(root, "11", 0)
    _kitti_frame(root, "11", 5)
    _prediction(tmp_path / "pred", "11_000005")
    assert (
        submit_main(
            [
                "--pred",
                str(tmp_path / "pred"),
                "--out",
                str(tmp_path / "sub"),
                "--kitti-root",
                str(root),
                "--sequences",
                "11",
                "--quiet",
            ]
        )
        == 1
    )
    assert "1 of 2 frames have no prediction, e.g. 11_000000" in capsys.readouterr().err
    write_prediction(tmp_path / "bad", "11_000000", np.zeros((256, 256, 32), np.uint8), num_classes=17)
    (tmp_path / "bad" / "notatoken.npz").write_bytes((tmp_path / "bad" / "11_000000.npz").read_bytes())
    assert submit_main(["--pred", str(tmp_path / "bad"), "--out", str(tmp_path / "s2"), "--quiet"]) == 1
    assert "notatoken" in capsys.readouterr().err
