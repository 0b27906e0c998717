"""Choosing k per query voxel: Gumbel-Softmax relaxation with a straight-through estimator (paper Sec. 3.1).

An MLP gives logits ``z`` over candidate neighbourhood sizes ``c_1 < ... < c_J`` (default 1, 2, 3, 4).

- ``expectation`` (the paper's reading, default): ``p = GumbelSoftmax(z)``, ``E = sum_j p_j c_j``; the
  forward value is the candidate nearest to ``E`` (rounding, for consecutive integers), the backward
  pass uses ``dE`` (straight-through: ``k = E + (round(E) - E).detach()``).
- ``onehot``: ``y = onehot(argmax p) - p.detach() + p``, ``k = sum_j y_j c_j`` (the usual hard
  Gumbel-Softmax straight-through, the paper's Formula 4).

In eval mode no Gumbel noise is drawn, so inference is deterministic. Either way the forward value is an
integer in the candidate set and carries a gradient back to the logits.

The neighbour mask ``m_j = clamp(k - j, 0, 1)`` (slot j = 0..k_max-1 is used when j < k) then passes that
gradient on: its value is exactly 0 or 1 at an integer k, and torch's clamp lets the gradient through at
the two slots on either side of the boundary.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

K_MODES = ("expectation", "onehot")


def select_k(
    logits: Tensor, candidates: Tensor, tau: float = 1.0, mode: str = "expectation", hard_noise: bool = True
) -> Tensor:
    """(N, J) logits over (J,) ascending candidate values -> (N,) float k, integer-valued forward,
    straight-through backward. ``hard_noise`` False skips the Gumbel noise (eval)."""
    if logits.ndim != 2 or logits.shape[1] != candidates.numel():
        raise ValueError(f"logits must be (N, {candidates.numel()}), got {tuple(logits.shape)}")
    if mode not in K_MODES:
        raise ValueError(f"k mode must be one of {K_MODES}, got {mode!r}")
    c = candidates.to(logits.dtype)
    if hard_noise:
        p = F.gumbel_softmax(logits, tau=tau, hard=False, dim=1)
    else:
        p = F.softmax(logits / tau, dim=1)
    if mode == "onehot":
        hard = F.one_hot(p.argmax(dim=1), c.numel()).to(p.dtype)
        y = hard - p.detach() + p
        return y @ c
    e = p @ c
    nearest = c[(e[:, None] - c[None, :]).abs().argmin(dim=1)]
    return e + (nearest - e).detach()


def neighbour_mask(k: Tensor, k_max: int) -> Tensor:
    """(N,) k (integer-valued, differentiable) -> (N, k_max) mask, 1 for slots j < k, else 0."""
    j = torch.arange(k_max, device=k.device, dtype=k.dtype)
    return torch.clamp(k[:, None] - j[None, :], 0.0, 1.0)


class KSelector(torch.nn.Module):
    """The MLP that predicts k from a query feature, plus `select_k`."""

    def __init__(
        self, channels: int, candidates: Sequence[int], hidden: int = 64, tau: float = 1.0, mode: str = "expectation"
    ) -> None:
        super().__init__()
        cands = sorted(int(c) for c in candidates)
        if not cands or cands[0] < 1 or len(set(cands)) != len(cands):
            raise ValueError(f"k candidates must be distinct positive integers, got {list(candidates)}")
        self.register_buffer("candidates", torch.tensor(cands, dtype=torch.float32), persistent=False)
        self.mlp = torch.nn.Sequential(
            torch.nn.Linear(channels, hidden), torch.nn.ReLU(inplace=True), torch.nn.Linear(hidden, len(cands))
        )
        self.tau, self.mode = tau, mode

    @property
    def k_max(self) -> int:
        return int(self.candidates[-1].item())

    def forward(self, query_features: Tensor) -> Tensor:
        """(N, C) -> (N,) k."""
        return select_k(self.mlp(query_features), self.candidates, self.tau, self.mode, hard_noise=self.training)
