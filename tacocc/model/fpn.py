"""A feature pyramid neck (Lin et al., CVPR 2017): lateral 1x1 convs, a top-down path, 3x3 outputs.

Functional core :func:`top_down_merge` on tensors; :class:`FPN` holds the convolutions.
"""

from __future__ import annotations

from typing import List, Sequence

import torch.nn.functional as F
from torch import Tensor, nn


def top_down_merge(laterals: Sequence[Tensor]) -> List[Tensor]:
    """Fine-to-coarse laterals [(B, C, H_i, W_i)] -> ``P_i = L_i + up(P_{i+1})``, coarsest unchanged.

    ``up`` is nearest-neighbour resizing to ``(H_i, W_i)``, so odd sizes (e.g. 15 -> 8) are fine.
    """
    merged = list(laterals)
    for i in range(len(merged) - 1, 0, -1):
        merged[i - 1] = merged[i - 1] + F.interpolate(merged[i], size=merged[i - 1].shape[-2:], mode="nearest")
    return merged


class FPN(nn.Module):
    """Feature maps fine to coarse with ``in_channels`` -> the same number of maps, ``out_channels`` each."""

    def __init__(self, in_channels: Sequence[int], out_channels: int) -> None:
        super().__init__()
        if not in_channels:
            raise ValueError("FPN needs at least one input level")
        self.in_channels = tuple(int(c) for c in in_channels)
        self.out_channels = int(out_channels)
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in self.in_channels)
        self.output = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in self.in_channels)

    def forward(self, feats: Sequence[Tensor]) -> List[Tensor]:
        if len(feats) != len(self.in_channels):
            raise ValueError(f"FPN built for {len(self.in_channels)} levels, got {len(feats)}")
        for i, (f, c) in enumerate(zip(feats, self.in_channels)):
            if f.dim() != 4 or f.shape[1] != c:
                raise ValueError(f"FPN level {i} expects (B, {c}, H, W), got {tuple(f.shape)}")
        merged = top_down_merge([conv(f) for conv, f in zip(self.lateral, feats)])
        return [conv(m) for conv, m in zip(self.output, merged)]
