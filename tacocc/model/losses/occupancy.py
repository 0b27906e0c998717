"""The occupancy loss of the paper: ``L_occ = L_ce + L_lovasz`` (Sec. 3.3), with MonoScene's SCAL terms
as an option."""

from __future__ import annotations

from typing import Dict, Optional

from torch import Tensor

from tacocc.model.losses.cross_entropy import occupancy_ce_loss
from tacocc.model.losses.lovasz import lovasz_softmax_loss
from tacocc.model.losses.scal import geo_scal_loss, sem_scal_loss


def occupancy_loss(
    logits: Tensor,
    labels: Tensor,
    class_weights: Optional[Tensor] = None,
    lovasz: bool = True,
    scal: bool = False,
    empty_index: int = 0,
    ignore_index: int = 255,
) -> Dict[str, Tensor]:
    """The terms for logits (B, C, X, Y, Z) and labels (B, X, Y, Z); ``"total"`` is their sum.

    Keys: ``ce``, ``lovasz`` (if ``lovasz``), ``geo_scal`` and ``sem_scal`` (if ``scal``), ``total``.
    """
    terms = {"ce": occupancy_ce_loss(logits, labels, class_weights, ignore_index)}
    if lovasz:
        terms["lovasz"] = lovasz_softmax_loss(logits, labels, "present", False, ignore_index)
    if scal:
        terms["geo_scal"] = geo_scal_loss(logits, labels, empty_index, ignore_index)
        terms["sem_scal"] = sem_scal_loss(logits, labels, ignore_index)
    total = terms["ce"]
    for name, value in terms.items():
        if name != "ce":
            total = total + value
    terms["total"] = total
    return terms
