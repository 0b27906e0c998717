"""The cascaded occupancy head (OpenOccupancy's CONet style), ending on the label grid.

Stage 1 (coarse): a few residual 3D conv blocks on the fused volume and a 1x1x1 classifier give coarse
logits at the volume resolution. Stage 2 (fine): the volume features are upsampled by ``cascade_ratio``
(trilinear) and, only at fine voxels whose coarse parent is predicted non-empty (plus, in training, where
the labels are occupied, so that misses are learnt), a point-wise MLP on [upsampled features, coarse
logits] refines the class; every other fine voxel keeps the upsampled coarse logits. When the fine grid
is not the label grid (the paper's 128 x 128 x 16 volume with ratio 2 against SurroundOcc's 200 x 200 x
16), the fine logits are resampled to the label grid, which is where predictions are compared.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..classes import EMPTY, IGNORE, NUM_CLASSES


@dataclass(frozen=True)
class HeadConfig:
    in_channels: int = 128
    channels: int = 64
    blocks: int = 2
    cascade_ratio: int = 2
    label_shape: Tuple[int, int, int] = (200, 200, 16)
    num_classes: int = NUM_CLASSES
    fine_hidden: int = 64
    empty_threshold: float = 0.5  # a coarse voxel is refined when P(non-empty) exceeds this


@dataclass
class HeadOutput:
    logits: Tensor  # (B, K, *label_shape): the prediction
    coarse_logits: Tensor  # (B, K, X, Y, Z) at the volume resolution
    refined: Tensor  # (B, *fine_shape) bool: fine voxels the MLP refined


class _ResBlock3d(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(c, c, 3, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(max(1, c // 16), c)
        self.conv2 = nn.Conv3d(c, c, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(max(1, c // 16), c)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)), inplace=True)
        return F.relu(x + self.norm2(self.conv2(y)), inplace=True)


COARSE_LABEL_RULES = ("nearest", "occupied")


def downsample_labels(labels: Tensor, shape: Tuple[int, int, int], rule: str = "nearest", num_classes: int = NUM_CLASSES) -> Tensor:
    """(B, X, Y, Z) labels -> (B, *shape) for supervising a coarser grid.

    ``nearest``: one voxel of each block (nearest sampling). ``occupied``: a block is occupied when any
    of its voxels is (its label: the most frequent occupied class, the lowest on a tie), else 255 when all
    its voxels are ignore, else empty (0); as in MonoScene's SSC downsampling, but keeping every occupied
    block, so that surfaces one fine voxel thick (SemanticKITTI's 0.2 m road) survive a cascade of 4.
    """
    if rule == "nearest":
        return F.interpolate(labels[:, None].float(), size=shape, mode="nearest")[:, 0].long()
    if rule != "occupied":
        raise ValueError(f"coarse label rule must be one of {COARSE_LABEL_RULES}, got {rule!r}")
    B, X, Y, Z = labels.shape
    x, y, z = shape
    if X % x or Y % y or Z % z:
        raise ValueError(f"labels {tuple(labels.shape[1:])} do not split into blocks of {shape}")
    rx, ry, rz = X // x, Y // y, Z // z
    blocks = labels.reshape(B, x, rx, y, ry, z, rz).permute(0, 1, 3, 5, 2, 4, 6).reshape(-1, rx * ry * rz)
    occupied = (blocks != EMPTY) & (blocks != IGNORE)
    out = torch.where((blocks == IGNORE).all(1), IGNORE, EMPTY).to(labels.dtype)
    rows = occupied.any(1).nonzero()[:, 0]
    if len(rows):
        sub, occ = blocks[rows], occupied[rows]
        counts = torch.zeros(len(rows), num_classes, dtype=torch.int32, device=labels.device)
        counts.scatter_add_(1, torch.where(occ, sub, 0).clamp(max=num_classes - 1), occ.to(torch.int32))
        counts[:, EMPTY] = -1
        out[rows] = counts.argmax(1).to(labels.dtype)  # argmax returns the first maximum: the lowest class
    return out.reshape(B, x, y, z)


def sample_fine(volume: Tensor, batch: Tensor, fine_idx: Tensor, fine_shape: Tuple[int, int, int]) -> Tensor:
    """Trilinear samples of (B, C, X, Y, Z) at the centres of fine voxels (P, 3) of ``fine_shape`` -> (P, C),
    equal to ``F.interpolate(volume, fine_shape, mode="trilinear", align_corners=False)`` at those voxels."""
    B, C = volume.shape[:2]
    out = volume.new_empty(batch.shape[0], C)
    sizes = torch.tensor(fine_shape, dtype=volume.dtype, device=volume.device)
    # normalised [-1, 1] coordinates of the fine centres; grid_sample wants (x=W, y=H, z=D) = (Z, Y, X) order
    norm = (fine_idx.to(volume.dtype) + 0.5) / sizes * 2 - 1
    for bi in range(B):
        sel = batch == bi
        if not bool(sel.any()):
            continue
        g = norm[sel].flip(1).view(1, 1, 1, -1, 3)
        out[sel] = F.grid_sample(volume[bi:bi + 1], g, mode="bilinear", align_corners=False, padding_mode="border")[0, :, 0, 0].T
    return out


class CascadedOccupancyHead(nn.Module):
    def __init__(self, cfg: HeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        self.stem = nn.Sequential(nn.Conv3d(cfg.in_channels, c, 1, bias=False), nn.GroupNorm(max(1, c // 16), c), nn.ReLU(inplace=True))
        self.blocks = nn.Sequential(*[_ResBlock3d(c) for _ in range(cfg.blocks)])
        self.coarse = nn.Conv3d(c, cfg.num_classes, 1)
        self.fine = nn.Sequential(
            nn.Linear(c + cfg.num_classes, cfg.fine_hidden), nn.ReLU(inplace=True),
            nn.Linear(cfg.fine_hidden, cfg.fine_hidden), nn.ReLU(inplace=True),
            nn.Linear(cfg.fine_hidden, cfg.num_classes),
        )

    def forward(self, fused: Tensor, labels: Optional[Tensor] = None) -> HeadOutput:
        """(B, C_in, X, Y, Z) fused volume (and, in training, (B, *label_shape) labels) -> logits."""
        x = self.blocks(self.stem(fused))
        coarse = self.coarse(x)
        r = self.cfg.cascade_ratio
        fine_shape = tuple(s * r for s in coarse.shape[2:])
        up_logits = F.interpolate(coarse, size=fine_shape, mode="trilinear", align_corners=False)
        with torch.no_grad():
            p_empty = torch.softmax(coarse, 1)[:, EMPTY]
            parent = (1 - p_empty) > self.cfg.empty_threshold
            refine = F.interpolate(parent[:, None].float(), size=fine_shape, mode="nearest")[:, 0] > 0
            if labels is not None:
                occupied = (labels != EMPTY) & (labels != IGNORE)
                if tuple(occupied.shape[1:]) != fine_shape:
                    occupied = F.interpolate(occupied[:, None].float(), size=fine_shape, mode="nearest")[:, 0] > 0
                refine = refine | occupied
        b, i, j, k = torch.nonzero(refine, as_tuple=True)
        # features only where refined: trilinear samples of the coarse volume, the same values a full
        # upsampling would give there, without materialising C x (fine grid) floats
        point_in = torch.cat([sample_fine(x, b, torch.stack([i, j, k], 1), fine_shape), up_logits[b, :, i, j, k]], dim=1)
        fine = up_logits.clone()
        fine[b, :, i, j, k] = up_logits[b, :, i, j, k] + self.fine(point_in)
        if fine_shape != tuple(self.cfg.label_shape):
            fine = F.interpolate(fine, size=tuple(self.cfg.label_shape), mode="trilinear", align_corners=False)
        return HeadOutput(fine, coarse, refine)
