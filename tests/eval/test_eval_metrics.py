"""Metrics against hand-counted cases, SurroundOcc's literal loop, and invariants."""

from __future__ import annotations

import numpy as np
import pytest
from eval_testdata import noisy_prediction, random_labels

from tacocc_eval.metrics import ConfusionAccumulator, ConfusionCoder, confusion_matrix, reference_scores, scores


def _scores_of(gts, preds):
    acc = ConfusionAccumulator(17)
    coder = ConfusionCoder(17)
    for g, p in zip(gts, preds):
        acc.add(coder.count(coder.base(np.asarray(g, np.uint8)), np.asarray(p, np.uint8)))
    return scores(acc.matrix[0])


def test_hand_counted_case():
    gt = np.array([0, 0, 1, 1, 2, 255], dtype=np.uint8)
    pred = np.array([0, 1, 1, 2, 2, 3], dtype=np.uint8)
    cm = confusion_matrix(gt, pred, 17)
    assert cm.sum() == 5  # the 255 voxel is left out
    assert cm[0, 0] == 1 and cm[0, 1] == 1 and cm[1, 1] == 1 and cm[1, 2] == 1 and cm[2, 2] == 1
    s = scores(cm)
    # class 1: TP 1 (voxel 2), labelled at 2 and 3, predicted at 1 and 2 -> 1 / 3
    # class 2: TP 1 (voxel 4), labelled at 4, predicted at 3 and 4 -> 1 / 2
    # class 3: predicted only where the label is 255 -> neither labelled nor predicted: no IoU
    assert s.class_iou[0] == pytest.approx(1 / 3) and s.class_iou[1] == pytest.approx(1 / 2)
    assert np.isnan(s.class_iou[2:]).all()
    # geometry: labelled occupied 2, 3, 4; predicted occupied 1, 2, 3, 4 -> 3 / 4
    assert s.geometry_iou == pytest.approx(3 / 4)
    assert s.num_defined == 2 and s.miou == pytest.approx((1 / 3 + 1 / 2) / 2)


def test_absent_classes_count_zero_under_the_kitti_convention():
    gt = np.array([0, 0, 1, 1, 2, 255], dtype=np.uint8)
    pred = np.array([0, 1, 1, 2, 2, 3], dtype=np.uint8)
    s = scores(confusion_matrix(gt, pred, 17), absent="zero")
    # the same two IoUs (1/3, 1/2); the 14 absent classes 3..16 count 0 in the mean over all 16
    assert s.class_iou[0] == pytest.approx(1 / 3) and (s.class_iou[2:] == 0).all()
    assert s.num_defined == 2 and s.miou == pytest.approx((1 / 3 + 1 / 2) / 16)
    with pytest.raises(ValueError, match="absent must be one of"):
        scores(confusion_matrix(gt, pred, 17), absent="nan")


def test_class_predicted_but_never_labelled_has_iou_zero():
    s = scores(confusion_matrix(np.array([0, 1], np.uint8), np.array([5, 1], np.uint8), 17))
    assert s.class_iou[4] == 0.0 and s.class_iou[0] == 1.0 and s.num_defined == 2 and s.miou == 0.5


def test_ignore_is_255_not_free():
    gt = np.array([0, 0, 0, 4, 255, 255], dtype=np.uint8)
    pred = np.array([4, 0, 0, 4, 4, 0], dtype=np.uint8)
    s = scores(confusion_matrix(gt, pred, 17))
    # The free voxel predicted as car counts against car (a mask on 0 would hide it and give 1.0).
    assert s.class_iou[3] == pytest.approx(1 / 2) and s.geometry_iou == pytest.approx(1 / 2)
    other = pred.copy()
    other[gt == 255] = [16, 7]  # anything predicted under 255 changes nothing
    assert np.array_equal(confusion_matrix(gt, other, 17), confusion_matrix(gt, pred, 17))


def test_split_sums_not_per_sample_means():
    # Sample A: one car voxel found (IoU 1). Sample B: three car voxels, none found (IoU 0).
    gts = [np.array([4, 0], np.uint8), np.array([4, 4, 4, 0], np.uint8)]
    preds = [np.array([4, 0], np.uint8), np.array([0, 0, 0, 0], np.uint8)]
    s = _scores_of(gts, preds)
    assert s.class_iou[3] == pytest.approx(1 / 4)  # 1 / (1 + 3), not the per-sample mean 0.5
    assert s.geometry_iou == pytest.approx(1 / 4)


def test_no_occupied_voxel_anywhere_gives_nan_not_zero():
    s = scores(confusion_matrix(np.zeros(5, np.uint8), np.zeros(5, np.uint8), 17))
    assert np.isnan(s.geometry_iou) and np.isnan(s.miou) and s.num_defined == 0


def test_agrees_with_surroundocc_loop_on_random_data():
    rng = np.random.default_rng(0)
    gts = [random_labels(rng, (12, 10, 4)) for _ in range(5)]
    preds = [noisy_prediction(rng, g, 0.4) for g in gts]
    fast, slow = _scores_of(gts, preds), reference_scores(gts, preds, 17)
    np.testing.assert_array_equal(fast.class_iou, slow.class_iou)
    assert fast.geometry_iou == slow.geometry_iou and fast.miou == slow.miou and fast.num_defined == 16


def test_voxel_permutation_invariance():
    rng = np.random.default_rng(1)
    gt = random_labels(rng, (8, 8, 4)).reshape(-1)
    pred = noisy_prediction(rng, gt, 0.5)
    perm = rng.permutation(gt.size)
    assert np.array_equal(confusion_matrix(gt, pred, 17), confusion_matrix(gt[perm], pred[perm], 17))


def test_class_permutation_permutes_the_ious():
    rng = np.random.default_rng(2)
    gt = random_labels(rng, (10, 10, 4))
    pred = noisy_prediction(rng, gt, 0.5)
    perm = np.concatenate([[0], 1 + rng.permutation(16)])  # old class c -> new class perm[c]
    lut = np.arange(256, dtype=np.uint8)
    lut[:17] = perm
    a, b = scores(confusion_matrix(gt, pred, 17)), scores(confusion_matrix(lut[gt], lut[pred], 17))
    np.testing.assert_allclose(b.class_iou[perm[1:] - 1], a.class_iou)
    assert b.geometry_iou == a.geometry_iou and b.miou == pytest.approx(a.miou)


def test_regions_split_the_counts():
    coder = ConfusionCoder(17, regions=np.array([0, 0, 1, 1, 2]), num_regions=3)
    cm = coder.count(coder.base(np.array([1, 255, 2, 0, 3], np.uint8)), np.array([1, 1, 0, 0, 4], np.uint8))
    assert cm.shape == (3, 17, 17) and cm.sum() == 4
    assert cm[0, 1, 1] == 1 and cm[1, 2, 0] == 1 and cm[1, 0, 0] == 1 and cm[2, 3, 4] == 1
    empty = coder.count(coder.base(np.array([1, 255, 2, 0, 3], np.uint8)), None)  # all-free prediction
    assert empty[0, 1, 0] == 1 and empty[2, 3, 0] == 1 and empty[:, :, 1:].sum() == 0


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="0..16"):
        confusion_matrix(np.zeros(3, np.uint8), np.array([0, 17, 0], np.uint8), 17)
    with pytest.raises(ValueError, match="shape"):
        confusion_matrix(np.zeros(3, np.uint8), np.zeros(4, np.uint8), 17)
    with pytest.raises(ValueError, match="regions"):
        ConfusionCoder(17, regions=np.array([0, 3]), num_regions=2)
    coder = ConfusionCoder(17)
    with pytest.raises(ValueError, match=r"or 255, found \[20\]"):
        coder.base(np.array([0, 20, 255], np.uint8))
    with pytest.raises(ValueError, match="found 17"):
        coder.count(coder.base(np.array([0, 1, 255], np.uint8)), np.array([0, 17, 0], np.uint8))
