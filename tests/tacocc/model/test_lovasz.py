"""Lovász-softmax against a slow per-class, per-pixel transcription of Berman et al. (2018)."""

from __future__ import annotations

import math

import pytest
import torch

from tacocc.model.losses.lovasz import lovasz_softmax, lovasz_softmax_loss


def jaccard_loss(mispredicted: set, foreground: set) -> float:
    """Delta_J(M) = |M| / |fg u M| (the Jaccard loss when the pixels M are wrong)."""
    union = foreground | mispredicted
    return len(mispredicted) / len(union) if union else 0.0


def reference_lovasz(probs: torch.Tensor, labels: torch.Tensor, ignore: int, classes="present") -> float:
    """probs (B, C, ...) as nested python floats; the Lovász extension evaluated step by step."""
    c = probs.shape[1]
    flat = probs.movedim(1, -1).reshape(-1, c).tolist()
    lab = labels.reshape(-1).tolist()
    pixels = [i for i, y in enumerate(lab) if y != ignore]
    chosen = sorted({lab[i] for i in pixels}) if classes == "present" else list(range(c))
    per_class = []
    for k in chosen:
        fg = {i for i in pixels if lab[i] == k}
        errors = {i: abs((1.0 if i in fg else 0.0) - flat[i][k]) for i in pixels}
        order = sorted(pixels, key=lambda i: -errors[i])
        loss, taken = 0.0, set()
        for i in order:
            before = jaccard_loss(taken, fg)
            taken.add(i)
            loss += errors[i] * (jaccard_loss(taken, fg) - before)
        per_class.append(loss)
    return sum(per_class) / len(per_class) if per_class else 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_reference_nd(seed):
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 5, 3, 4, 2, generator=gen, dtype=torch.float64)
    labels = torch.randint(0, 5, (2, 3, 4, 2), generator=gen)
    labels[torch.rand(labels.shape, generator=gen) < 0.2] = 255
    labels[labels == 3] = 1  # class 3 absent: 'present' and 'all' differ
    probs = torch.softmax(logits, 1)
    ours = lovasz_softmax_loss(logits, labels, ignore_index=255)
    assert math.isclose(ours.item(), reference_lovasz(probs, labels, 255), rel_tol=1e-12)
    ours_all = lovasz_softmax(probs, labels, classes="all")
    assert math.isclose(ours_all.item(), reference_lovasz(probs, labels, 255, "all"), rel_tol=1e-12)
    per = lovasz_softmax(probs, labels, per_sample=True)
    ref_per = sum(reference_lovasz(probs[b : b + 1], labels[b : b + 1], 255) for b in range(2)) / 2
    assert math.isclose(per.item(), ref_per, rel_tol=1e-12)


def test_ties_in_errors():
    # equal probabilities everywhere: many tied errors; the extension's value does not depend on their order
    probs = torch.full((1, 3, 6), 1 / 3, dtype=torch.float64)
    labels = torch.tensor([[0, 0, 1, 2, 2, 2]])
    assert math.isclose(lovasz_softmax(probs, labels).item(), reference_lovasz(probs, labels, 255), rel_tol=1e-12)


def test_perfect_prediction_is_zero_and_worst_is_one():
    labels = torch.tensor([[0, 1, 2, 1]])
    perfect = torch.nn.functional.one_hot(labels, 3).movedim(-1, 1).double()
    assert lovasz_softmax(perfect, labels).item() == 0.0
    wrong = torch.nn.functional.one_hot((labels + 1) % 3, 3).movedim(-1, 1).double()
    assert math.isclose(lovasz_softmax(wrong, labels).item(), 1.0)


def test_ignore_index_is_really_ignored():
    gen = torch.Generator().manual_seed(3)
    logits = torch.randn(1, 4, 5, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    labels = torch.randint(0, 4, (1, 5, 5), generator=gen)
    labels[0, :2] = 255
    loss = lovasz_softmax_loss(logits, labels)
    loss.backward()
    assert bool((logits.grad[0, :, :2] == 0).all()) and bool((logits.grad[0, :, 2:] != 0).any())
    other = logits.detach().clone()
    other[0, :, :2] = torch.randn(4, 2, 5, generator=gen, dtype=torch.float64) * 10
    assert lovasz_softmax_loss(other, labels).item() == loss.item()
    # an ignored class index does not count as a 'present' class
    only_ignored = torch.full((1, 5, 5), 255)
    assert lovasz_softmax_loss(logits, only_ignored).item() == 0.0


def test_gradients_flow_and_decrease_the_loss():
    gen = torch.Generator().manual_seed(4)
    logits = torch.randn(2, 3, 4, 4, 2, generator=gen, requires_grad=True)
    labels = torch.randint(0, 3, (2, 4, 4, 2), generator=gen)
    loss = lovasz_softmax_loss(logits, labels)
    (grad,) = torch.autograd.grad(loss, logits)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    assert lovasz_softmax_loss(logits.detach() - 0.5 * grad, labels) < loss


def test_shape_mismatch_is_rejected():
    with pytest.raises(ValueError, match="disagree"):
        lovasz_softmax_loss(torch.zeros(1, 3, 4, 4), torch.zeros(1, 4, 5, dtype=torch.long))


def test_the_integer_sort_of_errors_is_the_stable_float_sort():
    from tacocc.model.losses.lovasz import sort_errors_descending

    gen = torch.Generator().manual_seed(0)
    ties = (torch.rand(3000, generator=gen) * 4).round() / 4  # many equal values
    errors = torch.cat([ties, torch.rand(2000, generator=gen), torch.zeros(7), torch.ones(3)])
    for dtype in (torch.float32, torch.float64, torch.bfloat16):
        e = errors.to(dtype)
        got, perm = sort_errors_descending(e)
        ref = torch.sort(e.double(), descending=True, stable=True)
        assert torch.equal(perm, ref.indices), dtype
        assert torch.equal(got, e[ref.indices])
