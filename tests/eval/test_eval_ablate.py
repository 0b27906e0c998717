"""`tacocc-ablate`: the rows train, predict and score through the library's functions; the scores match a
literal reference over the prediction files; a rerun reuses the finished rows."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tacocc" / "train"))
from micro_config import FAST, micro  # noqa: E402

from tacocc.grid import nuscenes_occ_grid  # noqa: E402
from tacocc.predictions import read_prediction  # noqa: E402
from tacocc_eval.ablate import ablation_configs, main, run_ablation  # noqa: E402
from tacocc_eval.labels import CacheLabels  # noqa: E402
from tacocc_eval.metrics import reference_scores  # noqa: E402

pytestmark = pytest.mark.slow


def test_rows_are_the_base_config_with_each_ablation():
    rows = ablation_configs(micro(), ["base", "fix_k", "k1-2"])
    assert rows["base"].fuser.mode == "none"
    assert rows["fix_k"].fuser.mode == "fixed" and rows["fix_k"].fuser.fixed_k == 4
    assert rows["k1-2"].fuser.k_candidates == (1, 2)
    assert all(cfg.image == micro().image for cfg in rows.values())  # only the fuser changes
    with pytest.raises(ValueError, match="unknown ablation 'k9'"):
        ablation_configs(micro(), ["k9"])


def test_micro_ablation_scores_match_a_reference_and_reruns_reuse_the_rows(synth_cache, tmp_path, capsys):
    out = tmp_path / "abl"
    train_cfg = replace(FAST, steps=1, checkpoint_every=1)
    results, tables = run_ablation(
        micro(), ["base", "fix_k"], train_cfg, synth_cache, out, "val", ranges=[25], show_progress=False
    )
    assert [r.name for r in results] == ["base", "fix_k"]
    printed = capsys.readouterr().out
    assert "mIoU" in printed and "base" in printed and "fix_k" in printed

    grid = nuscenes_occ_grid()
    labels = CacheLabels(synth_cache, "val", grid)
    tokens = list(labels.tokens())
    assert len(tokens) == 3  # the second synthetic scene's three keyframes
    for r in results:
        run = out / r.name
        assert (
            json.loads((run / "config.json").read_text())["model"]["fuser"]["mode"]
            == {"base": "none", "fix_k": "fixed"}[r.name]
        )
        preds = [read_prediction(run / "pred" / f"{t}.npz", grid, 17).labels for t in tokens]
        want = reference_scores([labels.labels(t) for t in tokens], preds, 17)
        got = r.scores()
        assert got.geometry_iou == pytest.approx(want.geometry_iou, abs=1e-12)
        assert got.miou == pytest.approx(want.miou, abs=1e-12) or (np.isnan(got.miou) and np.isnan(want.miou))
    written = sorted(p.name for p in (out / "tables").iterdir())
    assert {"tables.md", "results.json"} <= set(written) and (
        out / "tables" / "figures" / "per_class_iou.png"
    ).is_file()

    # a rerun finds the row trained and only predicts and scores again: the same counts
    stamp = (out / "fix_k" / "log.csv").stat().st_mtime_ns
    again, _ = run_ablation(
        micro(), ["fix_k"], train_cfg, synth_cache, out, "val", ranges=[25], show_progress=False, print_results=False
    )
    assert (out / "fix_k" / "log.csv").stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(again[0].confusion, results[1].confusion)
    assert capsys.readouterr().out == ""


def test_cli_rejects_bad_rows_and_an_ablated_preset(synth_cache, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--cache", str(synth_cache), "--out", str(tmp_path), "--rows", "k9"])
    assert "unknown ablation 'k9'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--cache", str(synth_cache), "--out", str(tmp_path), "--preset", "tiny/base"])
    assert "without an ablation" in capsys.readouterr().err
