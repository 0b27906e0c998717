"""The training objective: the fine stage supervised at the refined voxels, the coarse stage on its grid."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from tacocc.model.batch import Batch
from tacocc.model.config import LossConfig
from tacocc.model.head import HeadOutput
from tacocc.model.losses.lovasz import lovasz_softmax_flat
from tacocc.model.objective import training_loss
from tacocc.model.tacocc import TACOccOutput


def _case():
    """A 2 x 2 x 1 coarse grid, ratio 2 -> a 4 x 4 x 2 fine (= label) grid; coarse voxel (1, 0, 0) refined."""
    torch.manual_seed(0)
    labels = torch.zeros(1, 4, 4, 2, dtype=torch.long)
    labels[0, 2, 0, 0] = 4  # inside coarse (1, 0, 0)
    labels[0, 3, 1, 1] = 11  # also inside coarse (1, 0, 0)
    labels[0, 0, 3, 0] = 255  # inside coarse (0, 1, 0), with seven empty voxels
    coarse = torch.randn(1, 17, 2, 2, 1, requires_grad=True)
    kids = torch.tensor([[0, 2 + a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    fine = torch.randn(8, 17, requires_grad=True)
    head = HeadOutput(None, coarse, kids, fine, (4, 4, 2))
    out = TACOccOutput(None, head, None, None, None, {})
    batch = Batch(torch.zeros(1, 1, 3, 2, 2), torch.eye(4)[None, None], [torch.zeros(0, 5)], labels)
    return out, batch, coarse, fine, kids, labels


def test_terms_against_a_hand_computed_case():
    out, batch, coarse, fine, kids, labels = _case()
    cfg = LossConfig(coarse_weight=0.7)
    terms = training_loss(out, batch, cfg)
    fine_labels = labels[0, kids[:, 1], kids[:, 2], kids[:, 3]]
    assert fine_labels.tolist() == [4, 0, 0, 0, 0, 0, 0, 11]
    assert torch.allclose(terms["ce"], F.cross_entropy(fine, fine_labels))
    assert torch.allclose(terms["lovasz"], lovasz_softmax_flat(fine.softmax(1), fine_labels))
    # coarse labels by the "occupied" rule, worked out by hand: (1, 0, 0) holds car (4) and driveable (11),
    # one voxel each: the lowest class wins the tie; (0, 1, 0) has an ignore voxel but is not all ignore: empty
    coarse_labels = torch.tensor([0, 0, 4, 0])  # (0,0), (0,1), (1,0), (1,1)
    flat = coarse.reshape(17, 4).T
    assert torch.allclose(terms["coarse_ce"], F.cross_entropy(flat, coarse_labels))
    assert torch.allclose(terms["coarse_lovasz"], lovasz_softmax_flat(flat.softmax(1), coarse_labels))
    expected = terms["ce"] + terms["lovasz"] + 0.7 * (terms["coarse_ce"] + terms["coarse_lovasz"])
    assert torch.allclose(terms["total"], expected) and torch.allclose(terms["occ"], expected)
    terms["total"].backward()
    assert fine.grad.abs().sum() > 0 and coarse.grad.abs().sum() > 0


def test_class_weights_and_the_rendering_term():
    out, batch, coarse, fine, kids, labels = _case()
    w = torch.rand(17) + 0.5
    out.extra_losses = {"rgb": torch.tensor(0.3), "pc": torch.tensor(2.0, requires_grad=True)}
    terms = training_loss(out, batch, LossConfig(lovasz=False, coarse_weight=0.0, lambda_pc=0.25), w)
    fine_labels = labels[0, kids[:, 1], kids[:, 2], kids[:, 3]]
    assert torch.allclose(terms["ce"], F.cross_entropy(fine, fine_labels, weight=w))
    assert "coarse_ce" not in terms and "lovasz" not in terms
    assert torch.allclose(terms["total"], 0.75 * terms["ce"] + 0.25 * 2.0)
