"""`tacocc-eval` end to end on the real 200 x 200 x 16 grid with a few samples."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from eval_testdata import noisy_prediction, random_labels, write_tiny_nuscenes

from tacocc.grid import nuscenes_occ_grid
from tacocc.predictions import write_prediction
from tacocc_eval.cli import main

GRID = nuscenes_occ_grid()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    rng = np.random.default_rng(0)
    scenes = {f"scene-{i}": [random_labels(rng, GRID.shape, 0.1, 0.02) for _ in range(2)] for i in range(2)}
    w = write_tiny_nuscenes(root, scenes)
    noisy = {}
    for t in w.tokens:
        write_prediction(
            root / "perfect",
            t,
            np.where(w.labels[t] == 255, 0, w.labels[t]),
            {1: 5, 3: 2},
            latency_ms=600.0,
            peak_mem_mb=11 * 1024,
            num_classes=17,
        )
        noisy[t] = noisy_prediction(rng, w.labels[t], 0.1)
        write_prediction(root / "noisy", t, noisy[t], num_classes=17)
    return w, root, noisy


def _args(w, *extra):
    return ["--occ-root", str(w.occ_root), "--dataroot", str(w.dataroot), "--version", w.version, *extra]


def test_end_to_end(world, capsys):
    w, root, noisy = world
    out = root / "out"
    rc = main(
        _args(
            w,
            "--pred",
            f"perfect={root / 'perfect'}",
            "--pred",
            str(root / "noisy"),
            "--compare-published",
            "--out",
            str(out),
            "--figures",
            "--bev",
            w.tokens[1],
        )
    )
    assert rc == 0
    text = capsys.readouterr().out
    for title in (
        "Runs side by side",
        "IoU per class",
        "square BEV windows",
        "Chosen k",
        "latency",
        "Tab. 3",
        "Tab. 4",
    ):
        assert title in text
    doc = json.loads((out / "results.json").read_text())
    perfect, noisy_run = doc["runs"]
    assert perfect["name"] == "perfect" and noisy_run["name"] == "noisy"
    assert perfect["ranges"]["all"]["IoU"] == 100.0 and perfect["ranges"]["all"]["mIoU"] == 100.0
    assert (
        perfect["kfreq"]["all"]["counts"] == {"1": 20, "3": 8} and perfect["efficiency"]["latency_median_ms"] == 600.0
    )

    gt = np.stack([w.labels[t] for t in w.tokens]).astype(np.int64)
    pred = np.stack([noisy[t] for t in w.tokens]).astype(np.int64)
    keep = gt != 255
    cm = np.zeros((17, 17), dtype=np.int64)
    np.add.at(cm, (gt[keep], pred[keep]), 1)
    assert np.array_equal(np.asarray(noisy_run["ranges"]["all"]["confusion"]), cm)
    inner = np.zeros((17, 17), dtype=np.int64)
    window = np.zeros(GRID.shape, bool)
    window[75:125, 75:125] = True  # 25 m square: centres -12.25 .. 12.25 m
    k25 = keep & window[None]
    np.add.at(inner, (gt[k25], pred[k25]), 1)
    assert np.array_equal(np.asarray(noisy_run["ranges"]["25m"]["confusion"]), inner)
    tp = np.diag(cm)[1:]
    miou = np.mean(tp / (cm.sum(1)[1:] + cm.sum(0)[1:] - tp)) * 100
    assert noisy_run["ranges"]["all"]["mIoU"] == pytest.approx(miou)

    for name in (
        "tables.md",
        "tables.tex",
        "per_class.csv",
        "ranges.csv",
        "kfreq.csv",
        "efficiency.csv",
        "figures/per_class_iou.png",
        f"figures/bev_{w.tokens[1]}.png",
    ):
        assert (out / name).is_file(), name
    assert "TACOcc(Ours)" in (out / "per_class.csv").read_text()


def test_missing_predictions_fail_unless_allowed(world, capsys, tmp_path):
    w, root, _ = world
    partial = tmp_path / "partial"
    shutil.copytree(root / "noisy", partial)
    (partial / f"{w.tokens[2]}.npz").unlink()
    (partial / "config.yaml").write_text("x: 1\n")
    assert main(_args(w, "--pred", str(partial), "--quiet")) == 1
    err = capsys.readouterr().err
    assert str(partial) in err and w.tokens[2] in err and "--missing" in err
    assert (
        main(
            _args(
                w,
                "--pred",
                str(partial),
                "--missing",
                "skip",
                "--ranges",
                "--quiet",
                "--out",
                str(tmp_path / "o"),
                "--format",
                "json",
            )
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "1 of 4 samples have no prediction" in err and "config.yaml" in err
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert doc["runs"][0]["samples_scored"] == 3 and list(doc["runs"][0]["ranges"]) == ["all"]


def test_bad_prediction_names_the_file(world, capsys, tmp_path):
    w, root, _ = world
    bad = tmp_path / "bad"
    shutil.copytree(root / "noisy", bad)
    with open(bad / f"{w.tokens[3]}.npz", "wb") as f:
        np.savez(f, labels=np.full(GRID.shape, 17, np.uint8), format_version=np.int64(1))
    assert main(_args(w, "--pred", str(bad), "--quiet")) == 1
    err = capsys.readouterr().err
    assert f"{bad / w.tokens[3]}.npz" in err and "17" in err and len(err.strip().splitlines()) == 1


def test_usage_errors(world, capsys, tmp_path):
    w, root, _ = world
    assert main(["--pred", str(root / "noisy"), "--cache", str(tmp_path)]) == 1  # a folder that is no cache
    assert f"{tmp_path / 'manifest.json'}: no manifest" in capsys.readouterr().err
    for argv in (
        _args(w, "--pred", str(root / "noisy"), "--grid", "semantickitti"),
        _args(w, "--pred", str(root / "noisy"), "--format", "md"),
        ["--pred", str(root / "noisy"), "--occ-root", str(w.occ_root)],
        _args(w, "--pred", str(root / "noisy"), "--ranges", "25", "25"),
    ):
        with pytest.raises(SystemExit) as info:
            main(argv)
        assert info.value.code == 2
    assert main(_args(w, "--pred", str(root / "noisy"), "--bev", "nosuchtoken", "--out", str(tmp_path))) == 1
    assert "nosuchtoken" in capsys.readouterr().err
