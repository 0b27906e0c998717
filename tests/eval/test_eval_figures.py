"""Bird's-eye views by hand, and the PNGs carry the paper's palette."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from tacocc.classes import PALETTE, SEMANTIC_CLASSES, class_index
from tacocc_eval.evaluate import RunResult
from tacocc_eval.figures import bev_image, bev_labels, save_bev, save_class_iou_bars
from tacocc_eval.runs import Inventory, PredictionRun

CAR, ROAD, VEG = class_index("car"), class_index("driveable_surface"), class_index("vegetation")


def _colours(path: Path) -> set:
    img = np.asarray(Image.open(path).convert("RGB")).reshape(-1, 3)
    return {tuple(c) for c in np.unique(img, axis=0).tolist()}


def test_bev_takes_the_highest_occupied_voxel():
    v = np.zeros((3, 2, 4), dtype=np.uint8)
    v[0, 0] = [ROAD, 0, CAR, 0]  # car above road
    v[1, 0] = [ROAD, 0, 0, 0]
    v[2, 1] = [ROAD, 255, 0, 0]  # unknown above the road shows as unknown
    assert bev_labels(v).tolist() == [[CAR, 0], [ROAD, 0], [0, 255]]


def test_bev_image_orientation():
    v = np.zeros((4, 3, 1), dtype=np.uint8)
    v[3, 2, 0] = CAR  # largest x (right), largest y (forward = up)
    img = bev_image(v)
    assert img.shape == (3, 4, 3)
    assert tuple(img[0, 3]) == PALETTE[CAR] and tuple(img[2, 0]) == PALETTE[0]


def test_figures_are_pngs_in_the_palette(tmp_path):
    gt = np.zeros((40, 40, 4), dtype=np.uint8)
    gt[:, :, 0] = ROAD
    gt[10:20, 10:16, 1] = CAR
    pred = gt.copy()
    pred[10:20, 10:16, 1] = VEG
    path = save_bev(tmp_path / "figs" / "bev.png", "tok", gt, {"run": pred, "none": None}, (-10, 10, -10, 10))
    colours = _colours(path)
    assert {PALETTE[CAR], PALETTE[ROAD], PALETTE[VEG]} <= colours

    cm = np.zeros((17, 17), dtype=np.int64)
    cm[CAR, CAR], cm[ROAD, ROAD], cm[ROAD, 0] = 5, 3, 1
    result = RunResult(PredictionRun("r", tmp_path), ("all",), cm[None], 1, Inventory(frozenset(), (), ()), "error")
    bars = save_class_iou_bars(tmp_path / "figs" / "bars.png", [result], {c: 10.0 for c in SEMANTIC_CLASSES})
    assert PALETTE[CAR] in _colours(bars) and PALETTE[ROAD] in _colours(bars)
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == ["bars.png", "bev.png"]
