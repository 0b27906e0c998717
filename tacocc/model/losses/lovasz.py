"""Lovász-softmax loss (Berman, Rannen Triki, Blaschko, CVPR 2018) for inputs of any rank.

The Jaccard loss of a class is a submodular set function of the mispredicted pixels; its Lovász
extension is a piecewise-linear surrogate evaluated at the vector of errors ``m_i = |fg_i - p_i|``:
sort the errors in decreasing order and take ``sum_i m_(i) * g_i``, where ``g_i`` is the increase of the
Jaccard loss when the i-th pixel joins the mispredicted set (:func:`lovasz_grad`). Voxels are pixels
here; an input (B, C, X, Y, Z) is flattened to (P, C).
"""

from __future__ import annotations

from typing import Sequence, Tuple, Union

import torch
from torch import Tensor

Classes = Union[str, Sequence[int]]


def lovasz_grad(gt_sorted: Tensor) -> Tensor:
    """(P,) 0/1 foreground flags in the order of decreasing error -> (P,) Jaccard-loss increments.

    With ``i`` pixels taken, the mispredicted set ``M_i`` gives ``J(M_i) = |M_i| / |fg u M_i|``
    ``= 1 - (|fg| - cumsum(fg)_i) / (|fg| + cumsum(1 - fg)_i)``; the increments are its differences.
    """
    gts = gt_sorted.sum()
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1.0 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if gt_sorted.numel() > 1:
        jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
    return jaccard


_SAME_SIZE_INT = {
    torch.float64: torch.int64,
    torch.float32: torch.int32,
    torch.float16: torch.int16,
    torch.bfloat16: torch.int16,
}


def sort_errors_descending(errors: Tensor) -> Tuple[Tensor, Tensor]:
    """(P,) non-negative errors -> (sorted descending, permutation), equal ties kept in index order.

    The bit pattern of a non-negative IEEE float read as a signed integer of the same width orders the
    same way as the float, so the sort runs on those integers, where torch uses a radix sort (about 10x
    faster than its float sort on the CPU at 80k elements). Ties may come out in another order than
    ``torch.sort``'s, which leaves the Lovasz extension's value unchanged (tied errors multiply the sum
    of their increments).
    """
    keys = errors.detach().contiguous().view(_SAME_SIZE_INT[errors.dtype])
    perm = torch.sort(keys.neg(), stable=True).indices
    return errors[perm], perm


def flatten_probs(probs: Tensor, labels: Tensor, ignore_index: int = 255) -> Tuple[Tensor, Tensor]:
    """(B, C, ...) and (B, ...) -> (P, C) and (P,) over the voxels whose label is not ``ignore_index``."""
    if probs.dim() < 2 or probs.shape[0] != labels.shape[0] or probs.shape[2:] != labels.shape[1:]:
        raise ValueError(f"probs (B, C, ...) {tuple(probs.shape)} and labels (B, ...) {tuple(labels.shape)} disagree")
    c = probs.shape[1]
    flat = probs.movedim(1, -1).reshape(-1, c)
    lab = labels.reshape(-1)
    keep = lab != ignore_index
    return flat[keep], lab[keep]


def lovasz_softmax_flat(probs: Tensor, labels: Tensor, classes: Classes = "present") -> Tensor:
    """Lovász-softmax of (P, C) probabilities and (P,) labels: the mean over classes of the extension.

    ``classes``: ``"present"`` (classes that occur in ``labels``), ``"all"``, or a list of indices.
    Returns a scalar; 0 (still attached to the graph) when no class qualifies or P = 0.
    """
    if probs.numel() == 0:
        return probs.sum() * 0.0
    c = probs.shape[1]
    if classes == "present":
        chosen = torch.unique(labels).tolist()
    elif classes == "all":
        chosen = list(range(c))
    else:
        chosen = [int(k) for k in classes]  # type: ignore[union-attr]
    losses = []
    for k in chosen:
        fg = (labels == k).to(probs.dtype)
        errors = (fg - probs[:, k]).abs()
        errors_sorted, perm = sort_errors_descending(errors)
        losses.append(torch.dot(errors_sorted, lovasz_grad(fg[perm])))
    if not losses:
        return probs.sum() * 0.0
    return torch.stack(losses).mean()


def lovasz_softmax(
    probs: Tensor, labels: Tensor, classes: Classes = "present", per_sample: bool = False, ignore_index: int = 255
) -> Tensor:
    """Lovász-softmax on probabilities (B, C, ...) (softmax already applied) and labels (B, ...).

    ``per_sample``: the mean over samples of each sample's loss, instead of one loss over the batch.
    """
    if per_sample:
        return torch.stack(
            [
                lovasz_softmax_flat(*flatten_probs(p[None], l[None], ignore_index), classes)
                for p, l in zip(probs, labels)
            ]
        ).mean()
    return lovasz_softmax_flat(*flatten_probs(probs, labels, ignore_index), classes)


def lovasz_softmax_loss(
    logits: Tensor, labels: Tensor, classes: Classes = "present", per_sample: bool = False, ignore_index: int = 255
) -> Tensor:
    """Lovász-softmax on logits (B, C, ...): softmax over dim 1, then :func:`lovasz_softmax`."""
    return lovasz_softmax(torch.softmax(logits, dim=1), labels, classes, per_sample, ignore_index)
