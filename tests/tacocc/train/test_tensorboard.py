"""TensorBoard logs beside log.csv: event files written, readable by TensorBoard's own reader, equal to
the CSV; the pictures; auto / on / off."""

from __future__ import annotations

import csv
from dataclasses import replace

import numpy as np
import pytest
from micro_config import FAST, micro

from tacocc.model.config import ABLATIONS
from tacocc.train.loop import train
from tacocc.train.tensorboard import TensorBoardUnavailable


def _micro_l_pc():
    cfg = ABLATIONS["l_pc"](micro())
    return replace(cfg, rendering=replace(cfg.rendering, max_anchors=256, iterations=1))


def _events(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tensorboard"), size_guidance={"scalars": 0, "images": 0, "histograms": 0})
    acc.Reload()
    return acc


def test_event_files_hold_the_logged_rows_the_k_histogram_and_pictures(synth_cache, tmp_path):
    cfg = replace(FAST, steps=4, log_every=1, image_every=2, split="val", tensorboard="on")
    rows = train(_micro_l_pc(), cfg, synth_cache, tmp_path / "run", show_progress=False)
    acc = _events(tmp_path / "run")
    tags = acc.Tags()
    for tag in (
        "loss/total",
        "loss/ce",
        "loss/lovasz",
        "loss/coarse_ce",
        "loss/coarse_lovasz",
        "loss/pc",
        "loss/rgb",
        "train/lr",
        "train/samples_per_s",
    ):
        assert tag in tags["scalars"], tag
    with open(tmp_path / "run" / "log.csv") as f:
        logged = list(csv.DictReader(f))
    assert [e.step for e in acc.Scalars("loss/total")] == [1, 2, 3, 4] == [int(r["step"]) for r in logged]
    assert np.allclose([e.value for e in acc.Scalars("train/lr")], [float(r["lr"]) for r in logged])
    assert np.allclose([e.value for e in acc.Scalars("loss/total")], [r["loss"] for r in rows])
    # chosen k: one bin per candidate, as many entries as queries
    hist = acc.Histograms("fuser/chosen_k")
    assert [h.step for h in hist] == [1, 2, 3, 4]
    assert hist[0].histogram_value.min >= 1 and hist[0].histogram_value.max <= 4 and hist[0].histogram_value.num > 100
    # pictures every image_every steps: the rendering module's views and the labels beside the prediction
    for tag, steps in (("rendering/real_top_rendered_bottom", [2, 4]), ("prediction/labels_left_coarse_right", [2, 4])):
        assert [im.step for im in acc.Images(tag)] == steps, tag
    image = acc.Images("rendering/real_top_rendered_bottom")[0]
    assert image.width == 6 * 128 + 5 * 2 and image.height == 2 * 72 + 2  # six 128 x 72 views, two rows


def test_tensorboard_off_and_auto_without_the_package(synth_cache, tmp_path, monkeypatch, capsys):
    cfg = replace(FAST, steps=1, split="val", tensorboard="off")
    train(micro(), cfg, synth_cache, tmp_path / "off", show_progress=False)
    assert not (tmp_path / "off" / "tensorboard").exists() and (tmp_path / "off" / "log.csv").is_file()

    import tacocc.train.tensorboard as tb

    monkeypatch.setattr(
        tb, "tensorboard_unavailable_reason", lambda: "ModuleNotFoundError: No module named 'tensorboard'"
    )
    train(micro(), replace(cfg, tensorboard="auto"), synth_cache, tmp_path / "auto", show_progress=False)
    assert not (tmp_path / "auto" / "tensorboard").exists()
    assert "tensorboard is not installed" in capsys.readouterr().out
    with pytest.raises(TensorBoardUnavailable, match="pip install tensorboard"):
        train(micro(), replace(cfg, tensorboard="on"), synth_cache, tmp_path / "on", show_progress=False)


def test_top_down_picture_counted_by_hand():
    from tacocc.train.tensorboard import top_down

    palette = np.array([[0, 0, 0], [10, 0, 0], [0, 20, 0], [0, 0, 30]], np.uint8)
    labels = np.zeros((3, 2, 4), np.int64)
    labels[0, 0, 1] = 1
    labels[0, 0, 3] = 2  # the top-most occupied voxel of column (0, 0) wins
    labels[2, 1, 0] = 3
    labels[1, 1, 2] = 255  # ignore is not occupied
    pic = top_down(labels, palette)
    assert pic.shape == (2, 3, 3)
    # rows are y from the top (y = 1 first), columns x
    assert pic[1, 0].tolist() == [0, 20, 0] and pic[0, 2].tolist() == [0, 0, 30]
    assert pic[0, 1].tolist() == [255, 255, 255] and pic[1, 1].tolist() == [255, 255, 255]
