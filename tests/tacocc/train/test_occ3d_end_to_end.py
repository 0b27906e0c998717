"""Occ3D-nuScenes end to end on the synthetic world: synth --occ3d -> prep --occ3d-root -> a few training
steps with the loss on camera-visible voxels -> predict -> tacocc-eval --occ3d-root --mask camera (and the
same numbers from the cache)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from micro_config import FAST, micro_occ3d

from tacocc.cache.dataset import CacheDataset
from tacocc.errors import DataError
from tacocc.grid import occ3d_grid
from tacocc.model.batch import collate
from tacocc.model.config import LossConfig, occ3d
from tacocc.model.objective import visible_labels
from tacocc.predictions import read_prediction
from tacocc.train.loop import check_cache, train
from tacocc.train.predict import predict
from tacocc_eval.cli import main as eval_main


def test_end_to_end(synth_dir, occ3d_cache, tmp_path):
    cfg = micro_occ3d()
    cfg = replace(cfg, loss=replace(cfg.loss, visibility_mask="camera"))
    run = tmp_path / "run"
    torch.manual_seed(0)
    rows = train(cfg, replace(FAST, steps=3), occ3d_cache, run, show_progress=False)
    losses = [r["loss"] for r in rows]
    assert all(math.isfinite(v) for v in losses) and losses[-1] < losses[0]
    assert json.loads((run / "config.json").read_text())["model"]["loss"]["visibility_mask"] == "camera"

    pred = tmp_path / "pred"
    assert predict(run, occ3d_cache, pred, "val", show_progress=False) == 3
    tokens = sorted(p.stem for p in pred.glob("*.npz"))
    assert read_prediction(pred / f"{tokens[0]}.npz", occ3d_grid(), 18).labels.shape == (200, 200, 16)

    docs = []
    for source in (["--occ3d-root", str(synth_dir / "occ3d")], ["--cache", str(occ3d_cache)]):
        out = tmp_path / f"eval{len(docs)}"
        assert (
            eval_main(
                [
                    "--pred",
                    f"micro={pred}",
                    *source,
                    "--split",
                    "val",
                    "--mask",
                    "camera",
                    "--out",
                    str(out),
                    "--bev",
                    tokens[0],
                    "--quiet",
                ]
            )
            == 0
        )
        docs.append(json.loads((out / "results.json").read_text()))
        assert (out / "figures" / f"bev_{tokens[0]}.png").stat().st_size > 1000
    a, b = (d["runs"][0]["ranges"]["all"] for d in docs)
    assert a["confusion"] == b["confusion"] and len(a["confusion"]) == 18
    # the camera mask: far fewer voxels scored than the 3 x 640,000 of the grid
    assert 0 < np.asarray(a["confusion"]).sum() < 0.8 * 3 * 200 * 200 * 16
    assert "mask camera" in docs[0]["label_source"]


def test_the_loss_mask_ignores_voxels_the_cameras_do_not_see(occ3d_cache):
    ds = CacheDataset(occ3d_cache, split="train")
    batch = collate([ds[0], ds[1]])
    assert set(batch.visibility) == {"camera", "lidar"} and batch.visibility["camera"].dtype == torch.bool
    masked = visible_labels(batch, "camera")
    seen = batch.visibility["camera"]
    assert torch.equal(masked[seen], batch.labels[seen]) and (masked[~seen] == 255).all()
    assert visible_labels(batch, "none") is batch.labels
    assert 0.05 < seen.float().mean() < 0.9
    batch.visibility = {}
    with pytest.raises(ValueError, match="no camera mask"):
        visible_labels(batch, "camera")


def test_presets_and_cache_checks(occ3d_cache, synth_cache):
    cfg = occ3d()
    assert cfg.labelset == "occ3d" and cfg.head.num_classes == 18 and cfg.head.label_shape == (200, 200, 16)
    assert cfg.pc_range == occ3d_grid().pc_range and cfg.loss.visibility_mask == "none"
    check_cache(occ3d_cache, replace(cfg, loss=replace(cfg.loss, visibility_mask="camera")))
    with pytest.raises(DataError, match="carry no visibility masks"):
        from tacocc.model.config import tiny

        t = tiny()
        check_cache(synth_cache, replace(t, loss=replace(t.loss, visibility_mask="camera")))
    with pytest.raises(DataError, match="--preset occ3d"):
        from tacocc.model.config import tiny

        check_cache(occ3d_cache, tiny())
    with pytest.raises(ValueError, match="visibility_mask must be one of"):
        LossConfig(visibility_mask="sky")
