"""Scene-class affinity losses of MonoScene (Cao & de Charette, CVPR 2022): ``geo_scal`` and ``sem_scal``.

Both push, per class, the soft precision, recall and specificity of the prediction over the whole
scene towards 1 with ``BCE(x, 1) = -log x``. Definitions as in MonoScene's ``ssc_loss.py`` (also used by
SurroundOcc and OpenOccupancy), voxels labelled ``ignore_index`` left out. Two guards that the original
lacks: a term whose denominator is 0 (e.g. recall when nothing is occupied) is dropped instead of
turning the loss into NaN, and the ratios are clamped to [0, 1] against float rounding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def _bce_to_one(x: Tensor, valid: Tensor) -> Tensor:
    """``BCE(x, 1)`` where ``valid`` (torch's -100 clamp of the log included), 0 elsewhere."""
    safe = torch.where(valid, x, torch.ones_like(x)).clamp(0.0, 1.0)
    return torch.where(
        valid, F.binary_cross_entropy(safe, torch.ones_like(safe), reduction="none"), torch.zeros_like(safe)
    )


def geo_scal_loss(logits: Tensor, labels: Tensor, empty_index: int = 0, ignore_index: int = 255) -> Tensor:
    """Geometry SCAL: occupied (any class but ``empty_index``) vs free. logits (B, C, ...), labels (B, ...)."""
    probs = torch.softmax(logits, dim=1)
    keep = labels != ignore_index
    empty_p = probs[:, empty_index][keep]
    occ_p = 1.0 - empty_p
    occ_t = (labels[keep] != empty_index).to(probs.dtype)
    inter = (occ_t * occ_p).sum()
    sums = torch.stack([occ_p.sum(), occ_t.sum(), (1.0 - occ_t).sum()])
    nums = torch.stack([inter, inter, ((1.0 - occ_t) * empty_p).sum()])
    valid = sums > 0
    return _bce_to_one(nums / torch.where(valid, sums, torch.ones_like(sums)), valid).sum()


def sem_scal_loss(logits: Tensor, labels: Tensor, ignore_index: int = 255) -> Tensor:
    """Semantic SCAL: per class present in ``labels``, BCE of precision, recall and specificity; mean.

    logits (B, C, ...), labels (B, ...). 0 when no voxel is labelled.
    """
    c = logits.shape[1]
    probs = torch.softmax(logits, dim=1).movedim(1, -1).reshape(-1, c)
    lab = labels.reshape(-1)
    keep = lab != ignore_index
    p, lab = probs[keep], lab[keep].long()
    t = F.one_hot(lab, c).to(p.dtype)  # (P, C)
    present = t.sum(0) > 0
    if not bool(present.any()):
        return logits.sum() * 0.0
    nominator = (p * t).sum(0)
    sums = torch.stack([p.sum(0), t.sum(0), (1.0 - t).sum(0)])  # (3, C)
    nums = torch.stack([nominator, nominator, ((1.0 - p) * (1.0 - t)).sum(0)])
    valid = sums > 0
    terms = _bce_to_one(nums / torch.where(valid, sums, torch.ones_like(sums)), valid)
    return terms.sum(0)[present].sum() / present.sum()
