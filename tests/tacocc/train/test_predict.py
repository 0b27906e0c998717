"""Predict writes the evaluation format; tacocc-eval reads it; the CLIs report bad input clearly."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from micro_config import FAST, micro

from tacocc.grid import nuscenes_occ_grid
from tacocc.predictions import read_prediction
from tacocc.train.cli import predict_main, train_main
from tacocc.train.loop import train
from tacocc.train.predict import config_from_dict, predict


@pytest.fixture(scope="module")
def trained(synth_cache, tmp_path_factory):
    run = tmp_path_factory.mktemp("run") / "r"
    torch.manual_seed(0)
    train(micro(), replace(FAST, steps=2), synth_cache, run, show_progress=False)
    return run


def test_config_round_trips_through_its_dict():
    cfg = micro()
    assert config_from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_predictions_carry_labels_k_latency_and_memory(trained, synth_cache, tmp_path):
    n = predict(trained, synth_cache, tmp_path / "pred", "val", show_progress=False)
    assert n == 3
    files = sorted((tmp_path / "pred").glob("*.npz"))
    assert len(files) == 3
    p = read_prediction(files[0], nuscenes_occ_grid(), 17)
    assert p.labels.shape == (200, 200, 16) and p.labels.dtype == np.uint8
    assert p.k_counts is not None and set(p.k_values.tolist()) <= {1, 2, 3, 4} and p.k_counts.sum() > 100
    assert p.latency_ms > 0 and p.peak_memory_mb > 0


def test_eval_reads_the_predictions(trained, synth_cache, tmp_path, capsys):
    from tacocc_eval.cli import main as eval_main

    predict(trained, synth_cache, tmp_path / "pred", "val", show_progress=False)
    assert (
        eval_main(
            [
                "--pred",
                f"micro={tmp_path / 'pred'}",
                "--cache",
                str(synth_cache),
                "--ranges",
                "25",
                "50",
                "100",
                "--out",
                str(tmp_path / "t"),
                "--format",
                "json",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "mIoU" in out and "micro" in out
    doc = json.loads((tmp_path / "t" / "results.json").read_text())
    assert doc["runs"]


def test_cli_errors(synth_cache, tmp_path, capsys):
    assert (
        predict_main(["--run", str(tmp_path / "none"), "--cache", str(synth_cache), "--out", str(tmp_path / "p")]) == 1
    )
    assert "no checkpoint" in capsys.readouterr().err
    for flag in ("--preset", "--config"):  # --config: the older name
        with pytest.raises(SystemExit):
            train_main([flag, "huge", "--cache", str(synth_cache), "--out", str(tmp_path / "r")])
        assert "unknown preset 'huge': presets are tiny, paper, kitti, kitti-paper, occ3d" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train_main(["--set", "head.max_refin=8", "--cache", str(synth_cache), "--out", str(tmp_path / "r")])
    assert "'max_refin' is not one of" in capsys.readouterr().err
