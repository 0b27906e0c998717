"""Labels made by `tacocc-prep labels` end to end: the synthetic world -> labels -> `tacocc-prep nuscenes
--occ-root` (the files read unchanged) -> a few training steps -> predict -> `tacocc-eval --occ-root`."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import torch
from micro_config import FAST, micro

from tacocc.cache.dataset import CacheDataset
from tacocc.grid import nuscenes_occ_grid
from tacocc.occupancy import load_occupancy
from tacocc.train.loop import train
from tacocc.train.predict import predict
from tacocc_eval.cli import main as eval_main
from tacocc_prep.cli import main as prep_main


def test_labels_to_cache_to_training_to_eval(synth_dir, tmp_path):
    dataroot = synth_dir / "nuscenes"
    occ = tmp_path / "occ"
    assert prep_main(["labels", "--dataroot", str(dataroot), "--out", str(occ), "--no-mesh", "--quiet"]) == 0
    cache = tmp_path / "cache"
    assert (
        prep_main(
            [
                "nuscenes",
                "--dataroot",
                str(dataroot),
                "--occ-root",
                str(occ),
                "--out",
                str(cache),
                "--quiet",
                "--samples-per-shard",
                "4",
            ]
        )
        == 0
    )
    manifest = json.loads((cache / "manifest.json").read_text())
    assert manifest["counts"]["written"] == 6 and manifest["source"]["occ_root"] == str(occ.resolve())
    # the cache holds our labels (noise 0 -> 255), not the world's
    ds = CacheDataset(cache, split="val")
    row = ds[0]
    ours = load_occupancy(occ / "samples" / f"{_lidar_name(synth_dir, ds.tokens[0])}.npy", nuscenes_occ_grid())
    labels = row["labels"].numpy() if hasattr(row["labels"], "numpy") else row["labels"]
    np.testing.assert_array_equal(labels, ours)

    run = tmp_path / "run"
    torch.manual_seed(0)
    rows = train(micro(), replace(FAST, steps=3), cache, run, show_progress=False)
    assert all(math.isfinite(r["loss"]) for r in rows)
    pred = tmp_path / "pred"
    assert predict(run, cache, pred, "val", show_progress=False) == 3
    out = tmp_path / "eval"
    assert (
        eval_main(
            [
                "--pred",
                f"micro={pred}",
                "--occ-root",
                str(occ),
                "--dataroot",
                str(dataroot),
                "--version",
                "v1.0-trainval",
                "--split",
                "val",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    doc = json.loads((out / "results.json").read_text())
    confusion = np.asarray(doc["runs"][0]["ranges"]["all"]["confusion"])
    assert confusion.shape == (17, 17) and confusion.sum() > 0.99 * 3 * 200 * 200 * 16  # only noise voxels left out


def _lidar_name(synth_dir, token: str) -> str:
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-trainval", dataroot=str(synth_dir / "nuscenes"), verbose=False)
    return nusc.get("sample_data", nusc.get("sample", token)["data"]["LIDAR_TOP"])["filename"].split("/")[-1]
