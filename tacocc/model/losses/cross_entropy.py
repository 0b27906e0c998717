"""Class-weighted cross-entropy for occupancy, with weights from class frequencies.

The weights follow OpenOccupancy's occupancy head (``balance_cls_weight``) and MonoScene's SSC loss:
``w_c = 1 / ln(f_c + 0.001)`` where ``f_c`` is the number of voxels of class ``c`` (empty included) over
the training labels. Frequent classes (empty: ~10^12 voxels in nuScenes-Occupancy) get ~0.036, rare ones
(~10^6) ~0.07: a mild, logarithmic rebalancing.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor


def class_histogram(labels: Tensor, num_classes: int, ignore_index: int = 255) -> Tensor:
    """Voxel count per class (C,) int64 over integer labels of any shape; ``ignore_index`` is skipped."""
    lab = labels.reshape(-1).long()
    lab = lab[lab != ignore_index]
    if lab.numel() and (int(lab.min()) < 0 or int(lab.max()) >= num_classes):
        raise ValueError(
            f"labels outside [0, {num_classes}) other than ignore {ignore_index}: "
            f"min {int(lab.min())}, max {int(lab.max())}"
        )
    return torch.bincount(lab, minlength=num_classes)


def class_weights_from_counts(counts: Tensor, eps: float = 0.001, min_count: float = 2.0) -> Tensor:
    """(C,) class voxel counts -> (C,) float32 weights ``1 / ln(max(count, min_count) + eps)``.

    ``min_count``: the formula is undefined or negative for counts <= 1 (an absent class in a small
    dataset); such classes are weighted as if they had ``min_count`` voxels, the largest weight.
    """
    counts = torch.as_tensor(counts, dtype=torch.float64)
    if counts.dim() != 1 or counts.numel() == 0 or bool((counts < 0).any()):
        raise ValueError(f"counts must be a non-empty 1-D tensor of non-negative numbers, got {counts}")
    if min_count <= 1.0:
        raise ValueError(f"min_count must be > 1 (ln of <= 1 is <= 0), got {min_count}")
    return (1.0 / torch.log(counts.clamp(min=min_count) + eps)).to(torch.float32)


def occupancy_ce_loss(
    logits: Tensor, labels: Tensor, class_weights: Optional[Tensor] = None, ignore_index: int = 255
) -> Tensor:
    """Cross-entropy of logits (B, C, ...) against labels (B, ...), mean over non-ignored voxels.

    With weights this is ``sum_i w_{y_i} nll_i / sum_i w_{y_i}`` (torch's weighted mean, as
    ``nn.CrossEntropyLoss(weight=w, ignore_index=255)`` in OpenOccupancy/MonoScene). 0 when every voxel
    is ignored.
    """
    if logits.shape[0] != labels.shape[0] or logits.shape[2:] != labels.shape[1:]:
        raise ValueError(f"logits (B, C, ...) {tuple(logits.shape)} and labels (B, ...) {tuple(labels.shape)} disagree")
    labels = labels.long()
    if not bool((labels != ignore_index).any()):
        return logits.sum() * 0.0
    w = None if class_weights is None else class_weights.to(device=logits.device, dtype=logits.dtype)
    return F.cross_entropy(logits, labels, weight=w, ignore_index=ignore_index, reduction="mean")
