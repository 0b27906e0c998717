"""Dynamic k: integer forward values in the candidate set, a straight-through gradient to the MLP."""

from __future__ import annotations

import pytest
import torch

from tacocc.model.dynamic_k import KSelector, neighbour_mask, select_k


@pytest.mark.parametrize("mode", ["expectation", "onehot"])
def test_forward_value_is_a_candidate_and_gradient_reaches_the_mlp(mode):
    torch.manual_seed(0)
    sel = KSelector(8, (1, 2, 3, 4), hidden=16, mode=mode).train()
    x = torch.randn(300, 8)
    k = sel(x)
    assert torch.all(k == k.round()) and set(k.tolist()) <= {1.0, 2.0, 3.0, 4.0}
    # a loss that depends on k only through the neighbour mask, as in the fuser
    mask = neighbour_mask(k, 4)
    assert set(mask.unique().tolist()) <= {0.0, 1.0}
    assert torch.equal(mask.sum(1), k)
    (mask * torch.arange(1.0, 5.0)).sum().backward()
    g = sel.mlp[0].weight.grad
    assert g is not None and g.abs().sum() > 0


def test_candidates_need_not_be_consecutive():
    torch.manual_seed(1)
    k = select_k(torch.randn(500, 3), torch.tensor([1.0, 4.0, 8.0]), mode="expectation")
    assert set(k.tolist()) <= {1.0, 4.0, 8.0}


def test_expectation_rounds_to_the_nearest_candidate_without_noise():
    # logits that put all mass on one candidate, and one that splits 2 and 3 evenly -> E = 2.5 -> 2 or 3
    big = 50.0
    logits = torch.tensor([[big, 0, 0, 0], [0, 0, 0, big], [0, big, big, 0]])
    k = select_k(logits, torch.tensor([1.0, 2.0, 3.0, 4.0]), hard_noise=False)
    assert k[0] == 1 and k[1] == 4 and k[2] in (2.0, 3.0)


def test_straight_through_gradient_equals_the_gradient_of_the_expectation():
    logits = torch.tensor([[0.3, -0.2, 0.5, 0.1]], requires_grad=True)
    c = torch.tensor([1.0, 2.0, 3.0, 4.0])
    select_k(logits, c, hard_noise=False).sum().backward()
    ref = logits.detach().clone().requires_grad_(True)
    (torch.softmax(ref, 1) @ c).sum().backward()
    assert torch.allclose(logits.grad, ref.grad)


def test_eval_mode_is_deterministic():
    sel = KSelector(4, (1, 2, 3, 4)).eval()
    x = torch.randn(50, 4)
    assert torch.equal(sel(x), sel(x))


def test_bad_candidates():
    with pytest.raises(ValueError, match="distinct positive"):
        KSelector(4, (0, 1))
