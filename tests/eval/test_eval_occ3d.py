"""tacocc-eval --occ3d-root against the Occ3D challenge's arithmetic, on hand-counted cases.

The reference below transcribes the challenge's ``Metric_mIoU`` (CVPR2023-3D-Occupancy-Prediction,
projects/mmdet3d_plugin/datasets/occ_metrics.py) step by step: mask the voxels, one 18 x 18 bincount per
sample summed over the split, per-class IoU, ``nanmean`` over classes 0..16; and the geometry IoU as
mmdet3d's ``OccMetric.compute_occ_iou`` (free = 17).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tacocc.labelsets import OCC3D
from tacocc.occ3d import FREE, GRID_SHAPE, from_challenge, labels_path, read_occ3d_prediction, write_labels
from tacocc.predictions import write_prediction
from tacocc_eval.cli import main as eval_main
from tacocc_eval.evaluate import EvalConfig, evaluate
from tacocc_eval.occ3d import Occ3DLabels
from tacocc_eval.runs import PredictionRun

OTHERS, CAR, TRUCK, ROAD, MANMADE = 0, 4, 10, 11, 15
A, B, C, D, E, F, G, H = ((i, 0, 0) for i in range(8))


def challenge_metric(samples, mask):
    """A literal transcription of Metric_mIoU.add_batch / count_miou (and OccMetric's geometry IoU)."""
    n = 18
    hist = np.zeros((n, n))
    for pred, gt, mask_lidar, mask_camera in samples:
        if mask == "camera":
            g, p = gt[mask_camera], pred[mask_camera]
        elif mask == "lidar":
            g, p = gt[mask_lidar], pred[mask_lidar]
        else:
            g, p = gt, pred
        g, p = g.flatten(), p.flatten()
        k = (g >= 0) & (g < n)
        hist += np.bincount(n * g[k].astype(int) + p[k].astype(int), minlength=n**2).reshape(n, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.diag(hist) / (hist.sum(1) + hist.sum(0) - np.diag(hist))
    geometry = (hist[:FREE, :FREE].sum() + hist[FREE + 1 :, FREE + 1 :].sum()) / (hist.sum() - hist[FREE, FREE])
    return iou, float(np.nanmean(iou[: n - 1])), float(geometry)


def _hand_case():
    """Two samples: (gt, pred) per voxel and which masks see it; every other voxel is free in both and
    seen by neither mask."""
    cells = [  # voxel, gt, pred, camera, lidar, sample
        (A, CAR, CAR, 1, 1, 0),
        (B, CAR, FREE, 1, 1, 0),
        (C, ROAD, ROAD, 0, 1, 0),
        (D, FREE, CAR, 1, 0, 0),
        (E, OTHERS, MANMADE, 0, 1, 0),
        (F, MANMADE, MANMADE, 1, 1, 0),
        (G, CAR, CAR, 1, 0, 1),
        (H, TRUCK, CAR, 0, 1, 1),
    ]
    samples = []
    for s in range(2):
        gt, pred = np.full(GRID_SHAPE, FREE, np.uint8), np.full(GRID_SHAPE, FREE, np.uint8)
        cam, lid = np.zeros(GRID_SHAPE, bool), np.zeros(GRID_SHAPE, bool)
        for v, g, p, c, l, k in cells:
            if k == s:
                gt[v], pred[v], cam[v], lid[v] = g, p, c, l
        samples.append((pred, gt, lid, cam))
    return samples


def _release(root, samples, tokens=("t0", "t1")):
    for (pred, gt, lid, cam), tok in zip(samples, tokens):
        write_labels(labels_path(root, "scene-0001", tok), gt, lid, cam)
    (root / "annotations.json").write_text(
        json.dumps(
            {"train_split": [], "val_split": ["scene-0001"], "scene_infos": {"scene-0001": {t: {} for t in tokens}}}
        )
    )


def _eval(tmp_path, root, pred_dir, *extra):
    out = tmp_path / f"eval{len(list(tmp_path.glob('eval*')))}"
    assert (
        eval_main(["--pred", f"ours={pred_dir}", "--occ3d-root", str(root), "--out", str(out), "--quiet", *extra]) == 0
    )
    return json.loads((out / "results.json").read_text())


# (mask, {class: IoU in %}, mIoU in %, geometry IoU in %), counted by hand in the module's cells:
HAND = [
    # camera sees A B D F G: car TP 2 (A, G) of gt 3 (A B G) and pred 3 (A D G): 2/4; manmade 1/1; the rest,
    # others included, has no voxel: skipped. Occupied: gt {A B F G}, pred {A D F G}, both {A F G}: 3/5
    ("camera", {"car": 50.0, "manmade": 100.0, "others": None, "truck": None}, 75.0, 60.0),
    # lidar sees A B C E F H: car 1/3; road 1; others 0/1; manmade 1/2 (E predicted manmade); truck 0/1
    (
        "lidar",
        {"car": 100 / 3, "driveable_surface": 100.0, "others": 0.0, "manmade": 50.0, "truck": 0.0},
        100 * (1 / 3 + 1 + 0 + 0.5 + 0) / 5,
        100 * 5 / 6,
    ),
    # every voxel: car 2/5 (pred car at A D G H); road 1; others 0; manmade 1/2; truck 0. Occupied 6/8
    (
        "none",
        {"car": 40.0, "driveable_surface": 100.0, "others": 0.0, "manmade": 50.0, "truck": 0.0},
        100 * (0.4 + 1 + 0 + 0.5 + 0) / 5,
        75.0,
    ),
]


@pytest.mark.parametrize("mask, per_class, miou, iou", HAND)
def test_hand_counted_masks_and_an_undefined_class(tmp_path, mask, per_class, miou, iou):
    samples = _hand_case()
    root = tmp_path / "occ3d"
    _release(root, samples)
    preds = tmp_path / "pred"
    preds.mkdir()
    # sample 0 as the challenge toolkit writes it (one unnamed array), sample 1 as tacocc-predict does
    np.savez_compressed(preds / "t0.npz", samples[0][0])
    write_prediction(preds, "t1", from_challenge(samples[1][0]), num_classes=18)
    doc = _eval(tmp_path, root, preds, "--mask", mask, "--split", "val")
    s = doc["runs"][0]["ranges"]["all"]
    for name, value in per_class.items():
        assert s["per_class"][name] == (None if value is None else pytest.approx(value)), name
    assert s["mIoU"] == pytest.approx(miou) and s["IoU"] == pytest.approx(iou)
    # ... and the challenge's own arithmetic agrees, class by class
    ref_iou, ref_miou, ref_geo = challenge_metric(samples, mask)
    assert 100 * ref_miou == pytest.approx(miou) and 100 * ref_geo == pytest.approx(iou)
    names = OCC3D.table_order  # the challenge's classes 0..16
    for c, name in enumerate(names):
        ours = s["per_class"][name]
        assert (ours is None and np.isnan(ref_iou[c])) or ours == pytest.approx(100 * ref_iou[c]), name
    notes = " ".join(doc["tables"]["per_class"]["notes"])
    assert "Metric_mIoU" in notes
    if mask == "camera":
        assert "(others" in notes and "mean over the other" in notes


def test_the_fast_path_equals_the_challenge_on_random_volumes(tmp_path):
    rng = np.random.default_rng(0)
    samples = []
    for _ in range(3):
        gt = rng.choice(18, GRID_SHAPE, p=[0.01] + [0.02] * 16 + [0.67]).astype(np.uint8)
        gt[gt == 3] = 5  # class 3 (bus) absent from the labels ...
        pred = np.where(rng.random(GRID_SHAPE) < 0.7, gt, rng.integers(0, 18, GRID_SHAPE)).astype(np.uint8)
        pred[pred == 3] = 17  # ... and from the predictions: undefined
        samples.append((pred, gt, rng.random(GRID_SHAPE) < 0.6, rng.random(GRID_SHAPE) < 0.4))
    root = tmp_path / "occ3d"
    _release(root, samples, ("a", "b", "c"))
    preds = tmp_path / "pred"
    preds.mkdir()
    for (pred, *_), tok in zip(samples, "abc"):
        np.savez_compressed(preds / f"{tok}.npz", semantics=pred)
    for mask in ("camera", "lidar", "none"):
        source = Occ3DLabels(root, "val", mask)
        cfg = EvalConfig(grid=OCC3D.grid, ranges=(), labelset=OCC3D, read_prediction=read_occ3d_prediction)
        s = evaluate(source, [PredictionRun("ours", preds)], cfg)[0].scores()
        ref_iou, ref_miou, ref_geo = challenge_metric(samples, mask)
        assert s.miou == pytest.approx(ref_miou, abs=1e-12) and s.geometry_iou == pytest.approx(ref_geo, abs=1e-12)
        ours = s.class_iou[[i - 1 for i in OCC3D.table_indices]]
        assert np.allclose(ours, ref_iou[:17], equal_nan=True) and np.isnan(ours[3]) and s.num_defined == 16


def test_compare_published_and_the_bev_figure(tmp_path):
    samples = _hand_case()
    root = tmp_path / "occ3d"
    _release(root, samples)
    preds = tmp_path / "pred"
    preds.mkdir()
    for (pred, *_), tok in zip(samples, ("t0", "t1")):
        np.savez_compressed(preds / f"{tok}.npz", semantics=pred)
    out = tmp_path / "e"
    assert (
        eval_main(
            [
                "--pred",
                f"ours={preds}",
                "--occ3d-root",
                str(root / "gts"),
                "--split",
                "all",
                "--compare-published",
                "--out",
                str(out),
                "--bev",
                "t0",
                "--figures",
                "--quiet",
            ]
        )
        == 0
    )
    doc = json.loads((out / "results.json").read_text())
    t = doc["tables"]["per_class"]
    rows = {r[0]: dict(zip(t["columns"], r)) for r in t["rows"]}
    assert (
        rows["DAOcc"]["mIoU"] == 53.82 and rows["DAOccV2"]["mIoU"] == 56.47 and rows["DAOcc"]["source"] == "published"
    )
    assert t["columns"][4] == "others"
    assert any("github.com/AlphaPlusTT/DAOcc" in n for n in t["notes"])
    assert "kfreq" not in doc["tables"] and "paper_components" not in doc["tables"]
    assert (out / "figures" / "bev_t0.png").stat().st_size > 1000 and (out / "figures" / "per_class_iou.png").is_file()


def test_bad_input_is_one_line_naming_the_file(tmp_path, capsys):
    samples = _hand_case()
    root = tmp_path / "occ3d"
    _release(root, samples)
    preds = tmp_path / "pred"
    preds.mkdir()
    for (pred, *_), tok in zip(samples, ("t0", "t1")):
        np.savez_compressed(preds / f"{tok}.npz", semantics=pred)
    args = ["--pred", str(preds), "--occ3d-root", str(root), "--split", "val", "--quiet"]
    # a labels.npz without mask_camera
    bad = labels_path(root, "scene-0001", "t1")
    np.savez_compressed(bad, semantics=samples[1][1], mask_lidar=samples[1][2].astype(np.uint8))
    assert eval_main(args) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(bad) in err and "missing array 'mask_camera'" in err
    # a token listed in annotations.json without labels: named before any work
    bad.unlink()
    assert eval_main(args) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(bad) in err and "no Occ3D labels for this sample" in err
    # a prediction of the wrong shape
    write_labels(bad, samples[1][1], samples[1][2], samples[1][3])
    np.savez_compressed(preds / "t1.npz", semantics=np.zeros((200, 200, 8), np.uint8))
    assert eval_main(args) == 1
    err = capsys.readouterr().err.strip()
    assert str(preds / "t1.npz") in err and "the grid is (200, 200, 16)" in err
    # a split annotations.json does not list
    assert eval_main(args[:-3] + ["--split", "test", "--quiet"]) == 1
    assert "no scene list for split 'test'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_main(args + ["--grid", "nuscenes"])
