"""The training objective: the paper's total loss, assembled from the terms the model produced.

``L_occ`` is the cascaded head's loss as OpenOccupancy trains it (the head the paper uses): ``CE +
Lovasz`` (+ geo/sem scal as an option) on the fine logits at the refined voxels, against the labels
there (``loss_point``), plus ``coarse_weight`` times the same terms on the whole coarse grid against the
labels downsampled to it (``loss_voxel``), and optional LSS depth supervision. With the rendering
module, ``L_total = (1 - lambda) L_occ + lambda L_pc`` (the paper's formula after the inner iterations;
L_rgb only moves the Gaussians inside the module and is reported, not back-propagated; in the "L_rgb
only" ablation row the initial Gaussians' L_rgb takes L_pc's place).
"""

from __future__ import annotations

from typing import Dict, Optional

import torch
from torch import Tensor

from ..ops.lss import depth_loss, lidar_depth_targets
from .batch import Batch
from .config import LossConfig
from .head import coarse_targets, labels_at
from .losses.occupancy import occupancy_loss
from .tacocc import TACOccOutput


def training_loss(
    out: TACOccOutput,
    batch: Batch,
    cfg: LossConfig,
    class_weights: Optional[Tensor] = None,
    depth_bins: Optional[Tensor] = None,
    image_hw=None,
) -> Dict[str, Tensor]:
    """Named terms and ``total`` (the one to back-propagate)."""
    if batch.labels is None:
        raise ValueError("training_loss needs a batch with labels")
    labels = visible_labels(batch, cfg.visibility_mask)
    head = out.head
    fine_labels = labels_at(labels, head.fine_index, head.fine_shape)
    # The losses in float32 whatever autocast made the logits: Lovasz's cumulative sums count voxels,
    # which bf16 (8 bits of mantissa) cannot past 256. The refined voxels go in as one (1, K, P) "volume".
    terms = occupancy_loss(
        _at_least_float32(head.fine_logits).T[None], fine_labels[None], class_weights, lovasz=cfg.lovasz, scal=cfg.scal
    )
    l_occ = terms.pop("total")
    if cfg.coarse_weight > 0:
        coarse_logits = _at_least_float32(head.coarse_logits)
        ratio = head.fine_shape[0] // coarse_logits.shape[2]
        coarse_labels = coarse_targets(
            labels, tuple(coarse_logits.shape[2:]), ratio, cfg.coarse_labels, num_classes=coarse_logits.shape[1]
        )
        coarse = occupancy_loss(coarse_logits, coarse_labels, class_weights, lovasz=cfg.lovasz, scal=cfg.scal)
        terms.update({f"coarse_{k}": v for k, v in coarse.items() if k != "total"})
        l_occ = l_occ + cfg.coarse_weight * coarse["total"]
    if cfg.depth_weight > 0 and depth_bins is not None:
        if batch.points is None:
            raise ValueError("depth supervision (loss.depth_weight > 0) needs the batch's points")
        logits = out.image.depth_logits
        targets = lidar_depth_targets(
            batch.points, batch.lidar_to_image, tuple(logits.shape[-2:]), image_hw, depth_bins
        )
        terms["depth"] = depth_loss(logits, targets)
        l_occ = l_occ + cfg.depth_weight * terms["depth"]
    terms["occ"] = l_occ
    # with the rendering module: L_pc after the inner loop, or, for the "L_rgb only" ablation row, the
    # photometric loss of the initial Gaussians (rgb_init) is what flows back into the network
    flows = next((k for k in ("pc", "rgb_init") if k in out.extra_losses), None)
    if flows is not None:
        terms.update({k: v.detach() if k == "rgb" else v for k, v in out.extra_losses.items()})
        total = (1 - cfg.lambda_pc) * l_occ + cfg.lambda_pc * out.extra_losses[flows]
    else:
        total = l_occ
    terms["total"] = total
    return terms


def _at_least_float32(t: Tensor) -> Tensor:
    return t.to(torch.promote_types(t.dtype, torch.float32))


def visible_labels(batch: Batch, mask: str, ignore_index: int = 255) -> Tensor:
    """(B, X, Y, Z) labels with the voxels outside the batch's ``mask`` visibility (``camera`` or
    ``lidar``) set to ``ignore_index``; ``none`` returns the labels unchanged."""
    if mask == "none":
        return batch.labels
    if mask not in batch.visibility:
        raise ValueError(
            f"the loss is restricted to {mask}-visible voxels, but the batch has no {mask} mask "
            "(only caches built with Occ3D labels carry them)"
        )
    return torch.where(batch.visibility[mask], batch.labels, torch.full_like(batch.labels, ignore_index))


def class_weights_from_label_counts(counts: Tensor) -> Tensor:
    """(17,) voxel counts of a training split (the cache's ``label_counts`` summed, ignore dropped) ->
    CE weights (OpenOccupancy / MonoScene: 1 / ln(f + 0.001))."""
    from .losses.cross_entropy import class_weights_from_counts

    return class_weights_from_counts(counts.to(torch.float64)).to(torch.float32)
