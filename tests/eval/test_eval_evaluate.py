"""The streaming evaluation against a direct all-at-once computation, and its handling of runs."""

from __future__ import annotations

import numpy as np
import pytest
from eval_testdata import MemoryLabels, noisy_prediction, random_labels

from tacocc.errors import DataError
from tacocc.predictions import write_prediction
from tacocc_eval.evaluate import EvalConfig, evaluate
from tacocc_eval.metrics import reference_scores
from tacocc_eval.runs import PredictionRun


def direct_confusion(gts, preds, grid, ranges, mode):
    """All samples stacked, one boolean mask per range, ``np.add.at``: no rings, no bincount."""
    gt = np.stack(gts).astype(np.int64)
    pred = np.stack(preds).astype(np.int64)
    masks = [grid.range_mask(r, mode) for r in sorted(ranges)] + [np.ones(grid.shape, dtype=bool)]
    out = np.zeros((len(masks), 17, 17), dtype=np.int64)
    for m, mask in enumerate(masks):
        keep = (gt != 255) & mask[None]
        np.add.at(out[m], (gt[keep], pred[keep]), 1)
    return out


def _data(grid, n=6, seed=0, flip=0.3):
    rng = np.random.default_rng(seed)
    gts = {f"tok{i}": random_labels(rng, grid.shape) for i in range(n)}
    preds = {t: noisy_prediction(rng, g, flip) for t, g in gts.items()}
    return gts, preds


def _write(directory, preds, **extra):
    for t, p in preds.items():
        write_prediction(directory, t, p, **extra, num_classes=17)
    return PredictionRun(directory.name, directory)


@pytest.mark.parametrize("mode", ["square", "radial"])
def test_streaming_equals_direct_computation(tmp_path, small_grid, mode):
    gts, preds = _data(small_grid)
    run = _write(tmp_path / "run", preds)
    ranges = (5.0, 2.0, 6.5)
    [res] = evaluate(MemoryLabels(gts), [run], EvalConfig(small_grid, ranges, mode))
    expected = direct_confusion(list(gts.values()), list(preds.values()), small_grid, ranges, mode)
    np.testing.assert_array_equal(res.confusion, expected)
    assert res.range_names == ("2m", "5m", "6.5m", "all") and res.samples_scored == 6
    ref = reference_scores(list(gts.values()), list(preds.values()), 17)
    np.testing.assert_array_equal(res.scores().class_iou, ref.class_iou)
    assert res.scores().geometry_iou == ref.geometry_iou
    assert 0 < expected[0].sum() < expected[1].sum() < expected[3].sum()  # the windows really cut


def test_sample_order_does_not_matter(tmp_path, small_grid):
    gts, preds = _data(small_grid, seed=3)
    run = _write(tmp_path / "run", preds)
    order = list(gts)
    a = evaluate(MemoryLabels(gts, order=order), [run], EvalConfig(small_grid))[0]
    b = evaluate(MemoryLabels(gts, order=order[::-1]), [run], EvalConfig(small_grid))[0]
    np.testing.assert_array_equal(a.confusion, b.confusion)


def test_runs_side_by_side_equal_runs_alone(tmp_path, small_grid):
    gts, preds = _data(small_grid, seed=4)
    _, other = _data(small_grid, seed=5, flip=0.6)
    a, b = _write(tmp_path / "a", preds), _write(tmp_path / "b", {t: other[t] for t in gts})
    both = evaluate(MemoryLabels(gts), [a, b], EvalConfig(small_grid))
    np.testing.assert_array_equal(
        both[0].confusion, evaluate(MemoryLabels(gts), [a], EvalConfig(small_grid))[0].confusion
    )
    np.testing.assert_array_equal(
        both[1].confusion, evaluate(MemoryLabels(gts), [b], EvalConfig(small_grid))[0].confusion
    )
    assert both[0].scores().miou > both[1].scores().miou


def test_missing_predictions_policies(tmp_path, small_grid):
    gts, preds = _data(small_grid, seed=6)
    run = _write(tmp_path / "run", {t: p for t, p in preds.items() if t != "tok2"})
    with pytest.raises(DataError, match="1 of 6 samples have no prediction, e.g. tok2") as info:
        evaluate(MemoryLabels(gts), [run], EvalConfig(small_grid, missing="error"))
    assert str(tmp_path / "run") in str(info.value)

    skip = evaluate(MemoryLabels(gts), [run], EvalConfig(small_grid, (), missing="skip"))[0]
    kept = [t for t in gts if t != "tok2"]
    expected = direct_confusion([gts[t] for t in kept], [preds[t] for t in kept], small_grid, (), "square")
    np.testing.assert_array_equal(skip.confusion, expected)
    assert skip.samples_scored == 5 and skip.inventory.missing == ("tok2",)

    empty = evaluate(MemoryLabels(gts), [run], EvalConfig(small_grid, (), missing="empty"))[0]
    filled = {**preds, "tok2": np.zeros(small_grid.shape, np.uint8)}
    expected = direct_confusion(list(gts.values()), [filled[t] for t in gts], small_grid, (), "square")
    np.testing.assert_array_equal(empty.confusion, expected)
    assert empty.samples_scored == 6


def test_bad_prediction_file_is_named(tmp_path, small_grid):
    gts, preds = _data(small_grid, n=2)
    run = _write(tmp_path / "run", preds)
    wrong = np.zeros((16, 16, 5), dtype=np.uint8)
    write_prediction(tmp_path / "run", "tok1", wrong, num_classes=17)
    with pytest.raises(DataError, match="shape") as info:
        evaluate(MemoryLabels(gts), [run], EvalConfig(small_grid))
    assert str(tmp_path / "run" / "tok1.npz") in str(info.value)


def test_kfreq_efficiency_and_observer(tmp_path, small_grid):
    gts = {t: np.zeros(small_grid.shape, np.uint8) for t in ("a", "b")}
    gts["a"][1, 1, 0] = 7  # a pedestrian: small
    gts["b"][2:6, 2:4, 0] = 4  # a car: large
    run = tmp_path / "run"
    write_prediction(run, "a", gts["a"], {1: 30, 2: 10}, latency_ms=100.0, peak_mem_mb=1000.0, num_classes=17)
    write_prediction(run, "b", gts["b"], np.array([4, 4, 3]), latency_ms=300.0, peak_mem_mb=3000.0, num_classes=17)
    seen = []
    [res] = evaluate(
        MemoryLabels(gts),
        [PredictionRun("r", run)],
        EvalConfig(small_grid),
        observer=lambda tok, gt, preds: seen.append((tok, preds["r"].sum())),
    )
    assert res.samples_with_k == 2
    assert res.kfreq["small"].counts == {1: 30, 2: 10} and res.kfreq["large"].counts == {3: 1, 4: 2}
    assert res.kfreq["all"].queries == 43
    e = res.efficiency
    assert (e.samples_with_latency, e.latency_mean_ms, e.latency_median_ms, e.latency_max_ms) == (
        2,
        200.0,
        200.0,
        300.0,
    )
    assert e.peak_memory_mb == 3000.0
    assert seen == [("a", 7), ("b", 4 * 8)]
    assert res.scores().geometry_iou == 1.0 and res.scores().num_defined == 2
