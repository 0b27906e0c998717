"""SemanticKITTI end to end on the synthetic world in the KITTI layout: synth -> prep -> a few training
steps -> predict (val and test) -> eval from the cache and from the dataset -> submission files."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from micro_config import FAST, micro_kitti

from tacocc import semantickitti as kitti
from tacocc.train.loop import check_cache, train
from tacocc.train.predict import predict
from tacocc_eval.cli import main as eval_main
from tacocc_eval.submission import main as submit_main
from tacocc_prep.cli import main as prep_main


@pytest.fixture(scope="module")
def kitti_world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ksynth") / "data"
    assert (
        prep_main(
            [
                "synth",
                "--layout",
                "semantickitti",
                "--out",
                str(out),
                "--scenes",
                "3",
                "--frames",
                "2",
                "--val-scenes",
                "1",
                "--test-scenes",
                "1",
                "--image-size",
                "320x96",
                "--seed",
                "3",
                "--quiet",
            ]
        )
        == 0
    )
    return out / "semantickitti"


@pytest.fixture(scope="module")
def kitti_cache(kitti_world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("kcache") / "c"
    assert (
        prep_main(
            [
                "semantickitti",
                "--root",
                str(kitti_world),
                "--split-file",
                str(kitti_world / "splits.json"),
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    return out


def test_end_to_end(kitti_world, kitti_cache, tmp_path):
    splits = json.loads((kitti_world / "splits.json").read_text())
    manifest = json.loads((kitti_cache / "manifest.json").read_text())
    assert manifest["labelset"] == "semantickitti"
    assert manifest["counts"]["by_split"] == {"train": 2 * len(splits["train"]), "val": 2, "test": 2}

    cfg = micro_kitti()
    run = tmp_path / "run"
    torch.manual_seed(0)
    rows = train(cfg, replace(FAST, steps=3), kitti_cache, run, show_progress=False)
    losses = [r["loss"] for r in rows]
    assert all(math.isfinite(v) for v in losses) and losses[-1] < losses[0]

    assert predict(run, kitti_cache, tmp_path / "val", "val", show_progress=False) == 2
    assert predict(run, kitti_cache, tmp_path / "test", "test", show_progress=False) == 2

    # the same scores from the cache and straight from the dataset's voxel files
    docs = []
    for source in (
        ["--cache", str(kitti_cache), "--split", "val"],
        ["--kitti-root", str(kitti_world), "--split-file", str(kitti_world / "splits.json"), "--split", "val"],
    ):
        out = tmp_path / f"eval{len(docs)}"
        assert eval_main(["--pred", f"kitti={tmp_path / 'val'}", *source, "--out", str(out), "--quiet"]) == 0
        docs.append(json.loads((out / "results.json").read_text()))
    a, b = (d["runs"][0]["ranges"]["all"] for d in docs)
    assert a["confusion"] == b["confusion"] and a["IoU"] == b["IoU"]
    assert len(a["confusion"]) == 20

    sub = tmp_path / "submission"
    assert (
        submit_main(
            [
                "--pred",
                str(tmp_path / "test"),
                "--out",
                str(sub),
                "--kitti-root",
                str(kitti_world),
                "--sequences",
                *splits["test"],
                "--quiet",
            ]
        )
        == 0
    )
    files = sorted(sub.rglob("*.label"))
    assert [f.relative_to(sub).as_posix() for f in files] == [
        f"sequences/{splits['test'][0]}/predictions/{f:06d}.label" for f in (0, 5)
    ]
    raw = np.fromfile(files[0], dtype="<u2")
    assert raw.size == 256 * 256 * 32
    assert set(np.unique(raw)) <= set(kitti.learning_map_inv().values())


def test_a_nuscenes_model_refuses_a_kitti_cache(kitti_cache):
    from tacocc.errors import DataError
    from tacocc.model.config import tiny

    with pytest.raises(DataError, match="its labels are semantickitti"):
        check_cache(kitti_cache, tiny())
