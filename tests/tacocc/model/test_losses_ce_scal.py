"""Class weights, weighted CE, MonoScene's SCAL losses and L_occ on tiny cases worked out by hand."""

from __future__ import annotations

import math

import pytest
import torch

from tacocc.model.losses.cross_entropy import class_histogram, class_weights_from_counts, occupancy_ce_loss
from tacocc.model.losses.occupancy import occupancy_loss
from tacocc.model.losses.scal import geo_scal_loss, sem_scal_loss


def logits_from_probs(p):
    """(B, C, ...) probabilities -> logits whose softmax gives them back."""
    return torch.log(torch.as_tensor(p, dtype=torch.float64))


def test_class_histogram_and_weights_by_hand():
    labels = torch.tensor([[0, 0, 0, 1, 255], [0, 2, 2, 255, 255]])
    counts = class_histogram(labels, 4)
    assert counts.tolist() == [4, 1, 2, 0]
    w = class_weights_from_counts(torch.tensor([10.0, 100.0, 0.0, 1e12]))
    expect = [1 / math.log(10.001), 1 / math.log(100.001), 1 / math.log(2.001), 1 / math.log(1e12 + 0.001)]
    assert w.dtype == torch.float32
    assert all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(w.tolist(), expect))
    with pytest.raises(ValueError, match="outside"):
        class_histogram(torch.tensor([0, 5]), 4)
    with pytest.raises(ValueError, match="non-negative"):
        class_weights_from_counts(torch.tensor([-1.0, 3.0]))


def test_weighted_ce_by_hand():
    # two voxels, three classes, one ignored voxel
    p = torch.tensor([[0.7, 0.2, 0.1], [0.1, 0.3, 0.6], [0.3, 0.3, 0.4]]).T[None]  # (1, 3, 3)
    labels = torch.tensor([[0, 2, 255]])
    w = torch.tensor([0.5, 1.0, 2.0])
    loss = occupancy_ce_loss(logits_from_probs(p), labels, w)
    expect = (0.5 * -math.log(0.7) + 2.0 * -math.log(0.6)) / (0.5 + 2.0)
    assert math.isclose(loss.item(), expect, rel_tol=1e-9)
    assert occupancy_ce_loss(logits_from_probs(p), torch.full((1, 3), 255)).item() == 0.0


def _two_class_case():
    # occupied probability [0.2, 0.7, 0.9] for labels [0, 1, 1]; a fourth voxel is ignored
    occ = torch.tensor([0.2, 0.7, 0.9, 0.5], dtype=torch.float64)
    probs = torch.stack([1 - occ, occ])[None]  # (1, 2, 4)
    labels = torch.tensor([[0, 1, 1, 255]])
    return logits_from_probs(probs), labels


def test_geo_scal_by_hand():
    logits, labels = _two_class_case()
    precision, recall, spec = 1.6 / 1.8, 1.6 / 2.0, 0.8 / 1.0
    expect = -math.log(precision) - math.log(recall) - math.log(spec)
    assert math.isclose(geo_scal_loss(logits, labels).item(), expect, rel_tol=1e-9)


def test_sem_scal_by_hand():
    logits, labels = _two_class_case()
    # class 0: p = [0.8, 0.3, 0.1], t = [1, 0, 0]; class 1: p = [0.2, 0.7, 0.9], t = [0, 1, 1]
    c0 = -math.log(0.8 / 1.2) - math.log(0.8 / 1.0) - math.log((0.7 + 0.9) / 2)
    c1 = -math.log(1.6 / 1.8) - math.log(1.6 / 2.0) - math.log(0.8 / 1.0)
    assert math.isclose(sem_scal_loss(logits, labels).item(), (c0 + c1) / 2, rel_tol=1e-9)
    # a class absent from the labels does not count
    three = torch.cat([logits, torch.full_like(logits[:, :1], -30.0)], 1)
    assert math.isclose(sem_scal_loss(three, labels).item(), (c0 + c1) / 2, rel_tol=1e-6)


def test_scal_without_occupied_voxels_stays_finite():
    logits = torch.randn(1, 3, 4, requires_grad=True)
    labels = torch.zeros(1, 4, dtype=torch.long)
    loss = geo_scal_loss(logits, labels) + sem_scal_loss(logits, labels)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()


def test_occupancy_loss_terms_sum():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 4, 3, 3, 2, generator=gen, requires_grad=True)
    labels = torch.randint(0, 4, (2, 3, 3, 2), generator=gen)
    labels[0, 0] = 255
    w = class_weights_from_counts(class_histogram(labels, 4))
    terms = occupancy_loss(logits, labels, w, scal=True)
    assert set(terms) == {"ce", "lovasz", "geo_scal", "sem_scal", "total"}
    assert math.isclose(
        terms["total"].item(), sum(terms[k].item() for k in ("ce", "lovasz", "geo_scal", "sem_scal")), rel_tol=1e-6
    )
    terms["total"].backward()
    assert logits.grad.abs().sum() > 0
    assert set(occupancy_loss(logits, labels)) == {"ce", "lovasz", "total"}
