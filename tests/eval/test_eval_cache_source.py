"""tacocc-eval reading its labels from a Parquet cache agrees with reading the SurroundOcc files."""

from __future__ import annotations

import json

import numpy as np

from tacocc.grid import nuscenes_occ_grid
from tacocc.predictions import write_prediction
from tacocc_eval.cli import main
from tacocc_eval.labels import CacheLabels, NuScenesOccLabels


def test_cache_labels_equal_the_label_files(synth_cache, synth_dir):
    grid = nuscenes_occ_grid()
    cache = CacheLabels(synth_cache, "val", grid)
    files = NuScenesOccLabels(synth_dir / "occupancy", synth_dir / "nuscenes", "v1.0-trainval", "val", grid)
    assert cache.tokens() == files.tokens() and len(cache.tokens()) == 3
    for t in cache.tokens():
        assert np.array_equal(cache.labels(t), files.labels(t))
        assert cache.scene(t) == files.scene(t) == "scene-0002"


def test_cli_gives_the_same_numbers_from_the_cache(synth_cache, synth_dir, tmp_path, capsys):
    grid = nuscenes_occ_grid()
    files = NuScenesOccLabels(synth_dir / "occupancy", synth_dir / "nuscenes", "v1.0-trainval", "val", grid)
    rng = np.random.default_rng(0)
    for t in files.tokens():
        pred = files.labels(t).copy()
        pred[pred == 255] = 0
        flip = rng.random(pred.shape) < 0.01  # a little damage so IoU is not trivially 100
        pred[flip] = rng.integers(0, 17, int(flip.sum()))
        write_prediction(tmp_path / "pred", t, pred, num_classes=17)
    a = main(
        [
            "--pred",
            str(tmp_path / "pred"),
            "--cache",
            str(synth_cache),
            "--out",
            str(tmp_path / "a"),
            "--format",
            "json",
            "--quiet",
        ]
    )
    b = main(
        [
            "--pred",
            str(tmp_path / "pred"),
            "--occ-root",
            str(synth_dir / "occupancy"),
            "--dataroot",
            str(synth_dir / "nuscenes"),
            "--version",
            "v1.0-trainval",
            "--out",
            str(tmp_path / "b"),
            "--format",
            "json",
            "--quiet",
        ]
    )
    assert a == b == 0
    ra = json.loads((tmp_path / "a" / "results.json").read_text())
    rb = json.loads((tmp_path / "b" / "results.json").read_text())
    assert ra["runs"] == rb["runs"]


def test_a_mask_needs_occ3d_labels(synth_cache, tmp_path, capsys):
    (tmp_path / "p").mkdir()
    assert main(["--pred", str(tmp_path / "p"), "--cache", str(synth_cache), "--mask", "camera", "--quiet"]) == 1
    assert "the cache holds nuscenes labels, which carry no visibility masks" in capsys.readouterr().err
