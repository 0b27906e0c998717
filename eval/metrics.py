"""Occupancy metrics with SurroundOcc's semantics, from confusion matrices summed over a whole split.

- Voxels whose ground truth is 255 (ignore) are left out, whatever was predicted there.
- Everything is summed over the split first and divided once at the end (not a mean of per-sample IoUs).
- Geometry IoU: occupied (1..C-1) vs free (0). Per-class IoU for 1..C-1 from the C x C confusion
  matrix ``cm[gt, pred]``: ``TP / (TP + FP + FN)``. mIoU is the mean over classes 1..C-1.
- A class with no voxel in the labels and none in the predictions (an *absent* class) has no IoU. What
  the mean does with it is each benchmark's convention (``ABSENT_CLASSES``): ``skip`` (nuScenes,
  Occ3D) leaves it out and ``Scores.num_defined`` says how many classes the mean covers: the Occ3D
  challenge's ``Metric_mIoU`` does the same (``np.nanmean``), and SurroundOcc's script would print NaN,
  which on a real split never happens since every class is present; ``zero`` (SemanticKITTI) counts
  it as IoU 0 in a mean over every class, as semantic-kitti-api's ``evaluate_completion.py`` does
  (its union carries a 1e-15 that turns 0 / 0 into 0).

The confusion is one ``np.bincount`` over ``(gt * R + region) * C + pred`` (no per-class loops, no
boolean mask); the region index lets one pass fill the matrices of several nested BEV ranges
(``ranges.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from tacocc.labelsets import IGNORE

ABSENT_CLASSES = ("skip", "zero")


@dataclass(frozen=True)
class Scores:
    """IoUs from one confusion matrix, as fractions (0..1); NaN where undefined."""

    geometry_iou: float
    class_iou: np.ndarray  # (C-1,) IoU of classes 1..C-1 (absent classes: NaN, or 0 under ``absent="zero"``)
    miou: float
    num_defined: int  # classes 1..C-1 that occur in the labels or the predictions


class ConfusionCoder:
    """Turns (gt, pred) voxel pairs into bin indices for one ``np.bincount`` per sample and run.

    ``regions``: optional (V,) region index per flattened voxel, 0..num_regions-1. The bin of a voxel is
    ``lane * S + (g * R + region) * C + pred`` with ``g = min(gt, C)`` and ``S = (C + 1) * R * C``: every
    valid triple lands below ``C*C*R`` within its lane and ground truth 255 in the extra row ``g = C``
    above it, so the ignore mask is one ``np.minimum``. The lane (voxel index mod ``LANES``) spreads the
    free/free voxels, most of a grid, over several counters: with one hot counter ``bincount`` waits on
    itself (measured 1.7x slower). ``base`` (per sample, shared by the runs) is everything but ``pred``; a run adds its uint8 prediction.
    """

    LANES = 4

    def __init__(self, num_classes: int, regions: Optional[np.ndarray] = None, num_regions: int = 1):
        if not 2 <= num_classes <= 255:
            raise ValueError(f"num_classes must be 2..255, got {num_classes}")
        self.num_classes = c = num_classes
        self.num_regions = r = int(num_regions)
        self.num_bins = c * c * r
        self._lane_stride = (c + 1) * r * c
        self._dtype = np.uint16 if self.LANES * self._lane_stride <= 2**16 else np.uint32
        self._regions = None
        if regions is not None:
            regions = np.asarray(regions)
            if regions.ndim != 1 or regions.size == 0 or regions.min() < 0 or regions.max() >= r:
                raise ValueError(f"regions must be a 1-D array of 0..{r - 1}")
            self._regions = regions.astype(np.int64)
        elif r != 1:
            raise ValueError("num_regions > 1 needs regions")
        self._voxel_code: Optional[np.ndarray] = None

    def _voxel_codes(self, size: int) -> np.ndarray:
        """(V,) lane * S + region * C: the part of the bin that depends on the voxel only."""
        if self._voxel_code is None or self._voxel_code.size != size:
            if self._regions is not None and self._regions.size != size:
                raise ValueError(f"ground truth has {size} voxels, the regions {self._regions.size}")
            code = (np.arange(size, dtype=np.int64) % self.LANES) * self._lane_stride
            if self._regions is not None:
                code += self._regions * self.num_classes
            self._voxel_code = code.astype(self._dtype)
        return self._voxel_code

    def base(self, gt: np.ndarray) -> np.ndarray:
        """(V,) codes of the ground truth (and regions); uint8 labels 0..C-1 or 255."""
        flat = np.ascontiguousarray(gt).reshape(-1)
        if flat.dtype != np.uint8:
            raise TypeError(f"ground truth must be uint8, got {flat.dtype}")
        c = self.num_classes
        if ((flat >= c) & (flat != IGNORE)).any():
            bad = np.unique(flat[(flat >= c) & (flat != IGNORE)])[:5].tolist()
            raise ValueError(f"ground truth must be 0..{c - 1} or {IGNORE}, found {bad}")
        codes = flat.astype(self._dtype)
        np.minimum(codes, c, out=codes)  # 255 -> row C, dropped below
        codes *= self.num_regions * c
        codes += self._voxel_codes(codes.size)
        return codes

    def count(self, base: np.ndarray, pred: Optional[np.ndarray]) -> np.ndarray:
        """(R, C, C) int64 confusion ``cm[region, gt, pred]`` of one sample; ``pred`` None means all free."""
        c, r = self.num_classes, self.num_regions
        if pred is None:
            codes = base
        else:
            flat = np.ascontiguousarray(pred).reshape(-1)
            if flat.dtype != np.uint8 or flat.size != base.size:
                raise ValueError(f"prediction must be uint8 with {base.size} voxels, got {flat.dtype} {flat.size}")
            if flat.size and flat.max() >= c:  # would spill into the next bin row
                raise ValueError(f"predictions must be 0..{c - 1}, found {int(flat.max())}")
            codes = base + flat
        counts = np.bincount(codes, minlength=self.LANES * self._lane_stride)
        counts = counts[: self.LANES * self._lane_stride].reshape(self.LANES, self._lane_stride).sum(axis=0)
        return counts[: self.num_bins].reshape(c, r, c).transpose(1, 0, 2)


class ConfusionAccumulator:
    """Streaming sum of (R, C, C) confusion matrices: memory independent of the number of samples."""

    def __init__(self, num_classes: int, num_regions: int = 1):
        self.matrix = np.zeros((num_regions, num_classes, num_classes), dtype=np.int64)
        self.num_samples = 0

    def add(self, confusion: np.ndarray) -> None:
        self.matrix += confusion
        self.num_samples += 1


def confusion_matrix(gt: np.ndarray, pred: np.ndarray, num_classes: int) -> np.ndarray:
    """(C, C) int64 confusion ``cm[gt, pred]`` of one pair of label arrays (any equal shape, uint8),
    ground truth 255 left out."""
    gt, pred = np.asarray(gt), np.asarray(pred)
    if gt.shape != pred.shape:
        raise ValueError(f"ground truth {gt.shape} and prediction {pred.shape} differ in shape")
    if pred.size and (pred.min() < 0 or pred.max() >= num_classes):
        raise ValueError(f"predictions must be 0..{num_classes - 1}")
    coder = ConfusionCoder(num_classes)
    return coder.count(coder.base(gt.astype(np.uint8)), pred.astype(np.uint8))[0].copy()


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    num, den = np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)
    out = np.full(np.broadcast(num, den).shape, np.nan)
    np.divide(num, den, out=out, where=den > 0)
    return out


def scores(cm: np.ndarray, absent: str = "skip") -> Scores:
    """IoUs of one (C, C) confusion matrix ``cm[gt, pred]`` (ignored voxels already left out).
    ``absent``: ``skip`` leaves absent classes out of the mean, ``zero`` counts them as 0 (module doc)."""
    if absent not in ABSENT_CLASSES:
        raise ValueError(f"absent must be one of {ABSENT_CLASSES}, got {absent!r}")
    cm = np.asarray(cm, dtype=np.int64)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1]:
        raise ValueError(f"confusion matrix must be square, got shape {cm.shape}")
    tp = np.diag(cm)
    gt_count, pred_count = cm.sum(axis=1), cm.sum(axis=0)
    class_iou = _ratio(tp, gt_count + pred_count - tp)[1:]
    occ_tp = cm[1:, 1:].sum()
    geometry = float(_ratio(occ_tp, gt_count[1:].sum() + pred_count[1:].sum() - occ_tp))
    defined = ~np.isnan(class_iou)
    if absent == "zero":
        class_iou = np.where(defined, class_iou, 0.0)
        return Scores(geometry, class_iou, float(class_iou.mean()), int(defined.sum()))
    miou = float(class_iou[defined].mean()) if defined.any() else float("nan")
    return Scores(geometry, class_iou, miou, int(defined.sum()))


def reference_scores(gts, preds, num_classes: int) -> Scores:
    """A slow, literal transcription of SurroundOcc's ``evaluation_semantic`` + its summation
    (per-class loops over boolean masks, summed over samples): the check for the fast path."""
    score = np.zeros((num_classes, 3), dtype=np.int64)  # (intersection, gt count, pred count)
    for gt, pred in zip(gts, preds):
        gt, pred = np.asarray(gt).reshape(-1), np.asarray(pred).reshape(-1)
        mask = gt != IGNORE
        g, p = gt[mask], pred[mask]
        for j in range(num_classes):
            if j == 0:
                score[0] += [((g != 0) & (p != 0)).sum(), (g != 0).sum(), (p != 0).sum()]
            else:
                score[j] += [((g == j) & (p == j)).sum(), (g == j).sum(), (p == j).sum()]
    iou = _ratio(score[:, 0], score[:, 1] + score[:, 2] - score[:, 0])
    defined = ~np.isnan(iou[1:])
    miou = float(iou[1:][defined].mean()) if defined.any() else float("nan")
    return Scores(float(iou[0]), iou[1:], miou, int(defined.sum()))
