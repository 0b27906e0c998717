"""The cascaded occupancy head (OpenOccupancy's CONet style), ending on the label grid.

Stage 1 (coarse): a few residual 3D conv blocks on the fused volume and a 1x1x1 classifier give coarse
logits at the volume resolution. Stage 2 (fine): the coarse voxels to refine are chosen, each split
into its ``cascade_ratio ** 3`` fine children, and at every child a point-wise MLP on [trilinear samples
of the coarse features, the trilinearly upsampled coarse logits] adds a correction to those logits.

Which coarse voxels are refined (:func:`refine_parents`): those the coarse stage calls non-empty
(``P(non-empty) > empty_threshold``), plus, in training, those holding an occupied label voxel, so that
misses are learnt. In training at most ``max_refine`` of them per sample are kept, drawn uniformly at
random (OpenOccupancy's ``fine_topk``): an untrained coarse stage calls almost every voxel non-empty,
and without the bound the fine stage would run on the whole fine grid. At inference nothing is capped.

Outputs: the fine logits at the refined children (``fine_index``, ``fine_logits``), which the training
objective supervises point by point (OpenOccupancy's ``loss_point``), and, when asked for (by default at
inference), the dense ``logits`` on the label grid: the upsampled coarse logits with the refined children
written in, resampled to the label grid when the fine grid is not it (the paper's 128 x 128 x 16 volume
with ratio 2 against SurroundOcc's 200 x 200 x 16), which is where predictions are compared.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..labelsets import EMPTY, IGNORE, NUSCENES

Shape3 = Tuple[int, int, int]


@dataclass(frozen=True)
class HeadConfig:
    in_channels: int = 128
    channels: int = 64
    blocks: int = 2
    cascade_ratio: int = 2
    label_shape: Shape3 = (200, 200, 16)
    num_classes: int = NUSCENES.num_classes  # the presets set it from their label set
    fine_hidden: int = 64
    empty_threshold: float = 0.5  # a coarse voxel is refined when P(non-empty) exceeds this
    max_refine: int = 4096  # coarse voxels refined per sample in training (0: no bound); all at inference


@dataclass
class HeadOutput:
    logits: Optional[Tensor]  # (B, K, *label_shape): the dense prediction; None when not asked for
    coarse_logits: Tensor  # (B, K, X, Y, Z) at the volume resolution
    fine_index: Tensor  # (P, 4) int64 (batch, i, j, k) of the refined voxels of the fine grid
    fine_logits: Tensor  # (P, K) their logits
    fine_shape: Shape3  # the fine grid: the volume times cascade_ratio

    @property
    def refined(self) -> Tensor:
        """(B, *fine_shape) bool: the fine voxels the MLP refined."""
        mask = torch.zeros(
            (self.coarse_logits.shape[0], *self.fine_shape), dtype=torch.bool, device=self.fine_index.device
        )
        f = self.fine_index
        mask[f[:, 0], f[:, 1], f[:, 2], f[:, 3]] = True
        return mask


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


def downsample_labels(labels: Tensor, shape: Shape3, rule: str = "nearest", *, num_classes: int) -> Tensor:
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


def coarse_targets(
    labels: Tensor, coarse_shape: Shape3, ratio: int, rule: str = "occupied", *, num_classes: int
) -> Tensor:
    """(B, *label_shape) labels -> (B, *coarse_shape) labels of the coarse stage by ``rule``
    (:func:`downsample_labels`). When the fine grid (``coarse_shape * ratio``) is not the label grid, the
    labels are first read at the fine voxels' centres (:func:`labels_at`), then downsampled."""
    fine_shape = tuple(s * ratio for s in coarse_shape)
    if rule == "occupied" and tuple(labels.shape[1:]) != fine_shape:
        labels = F.interpolate(labels[:, None].float(), size=fine_shape, mode="nearest-exact")[:, 0].long()
    return downsample_labels(labels, coarse_shape, rule, num_classes=num_classes)


def nearest_index(fine_idx: Tensor, fine_shape: Shape3, target_shape: Shape3) -> Tensor:
    """(P, 3) voxels of ``fine_shape`` -> (P, 3) voxels of ``target_shape`` holding their centres (the
    identity when the shapes agree; ``F.interpolate``'s ``nearest-exact`` picks the same voxels)."""
    if tuple(fine_shape) == tuple(target_shape):
        return fine_idx
    f = torch.tensor(fine_shape, device=fine_idx.device, dtype=torch.float64)
    t = torch.tensor(target_shape, device=fine_idx.device, dtype=torch.float64)
    return torch.floor((fine_idx.double() + 0.5) * t / f).long().minimum(t.long() - 1)


def labels_at(labels: Tensor, fine_index: Tensor, fine_shape: Shape3) -> Tensor:
    """(B, *label_shape) labels and (P, 4) fine voxels (batch, i, j, k) -> (P,) the label of the label-grid
    voxel that holds each fine voxel's centre."""
    ijk = nearest_index(fine_index[:, 1:], fine_shape, tuple(labels.shape[1:]))
    return labels[fine_index[:, 0], ijk[:, 0], ijk[:, 1], ijk[:, 2]]


def occupied_parents(labels: Tensor, coarse_shape: Shape3, ratio: int) -> Tensor:
    """(B, *label_shape) labels -> (B, *coarse_shape) bool: coarse voxels with a fine child whose label
    (as :func:`labels_at` reads it) is occupied."""
    occupied = (labels != EMPTY) & (labels != IGNORE)
    fine_shape = tuple(s * ratio for s in coarse_shape)
    if tuple(occupied.shape[1:]) != fine_shape:
        occupied = F.interpolate(occupied[:, None].float(), size=fine_shape, mode="nearest-exact")[:, 0] > 0
    B = labels.shape[0]
    X, Y, Z = coarse_shape
    return occupied.reshape(B, X, ratio, Y, ratio, Z, ratio).any(6).any(4).any(2)


def refine_parents(candidates: Tensor, max_per_sample: int = 0, generator: Optional[torch.Generator] = None) -> Tensor:
    """(B, X, Y, Z) bool candidate coarse voxels -> (Q, 4) int64 (batch, x, y, z) to refine, in that order:
    all of them, or, with ``max_per_sample > 0``, at most that many per sample, drawn uniformly without
    replacement.

    The draw gives every voxel of the grid a random priority and keeps the candidates with the smallest:
    one draw of fixed size whatever the candidates, so a candidate set that changes by one voxel (a
    probability rounding across the threshold on another thread count) changes the kept set by at most
    one voxel, and the random stream advances the same every step."""
    if max_per_sample <= 0:
        return torch.nonzero(candidates)
    B = candidates.shape[0]
    where = generator.device if generator is not None else candidates.device
    priority = torch.rand(candidates.shape, generator=generator, device=where).to(candidates.device)
    priority = torch.where(candidates, priority, torch.full_like(priority, 2.0)).reshape(B, -1)
    k = min(max_per_sample, priority.shape[1])
    keep = torch.topk(priority, k, dim=1, largest=False, sorted=False).indices  # (B, k) flat voxel indices
    keep = keep.sort(dim=1).values
    batch = torch.arange(B, device=candidates.device)[:, None].expand_as(keep)
    flat = candidates.reshape(B, -1)
    chosen = flat[batch, keep]  # fewer candidates than k: the rest of the k are non-candidates
    X, Y, Z = candidates.shape[1:]
    v = keep[chosen]
    return torch.stack([batch[chosen], v // (Y * Z), (v // Z) % Y, v % Z], 1)


def fine_children(parents: Tensor, ratio: int) -> Tensor:
    """(Q, 4) coarse voxels (batch, x, y, z) -> (Q * ratio^3, 4) their fine children, parent by parent."""
    r = torch.arange(ratio, device=parents.device)
    offsets = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    children = parents[:, None, 1:] * ratio + offsets[None]  # (Q, r^3, 3)
    batch = parents[:, None, :1].expand(-1, offsets.shape[0], 1)
    return torch.cat([batch, children], -1).reshape(-1, 4)


def pointwise_at_active(volume: Tensor, weight: Tensor, active: Optional[Tensor] = None) -> Tensor:
    """A bias-free 1x1x1 convolution, (B, C, X, Y, Z) with (O, C, 1, 1, 1) weight -> (B, O, X, Y, Z), computed
    only at the ``active`` voxels (B, X, Y, Z) bool (default: where some channel is non-zero); zero
    elsewhere, which is what the convolution gives where the volume is zero.

    The gradient reaches the weight as the dense convolution's does, and the volume at the active voxels
    only: pass as ``active`` every voxel whose features depend on anything upstream (the fuser's image
    and lidar queries), and the gradients of every parameter upstream are the dense convolution's too.

    Why: the fused volume is zero wherever neither modality has a feature (about 80% of ``tiny``'s
    voxels), and a dense 1x1x1 ``Conv3d`` spends its time, most of it in the backward pass, on those."""
    B, C, X, Y, Z = volume.shape
    O = weight.shape[0]
    if active is None:
        active = volume.detach().abs().amax(1) > 0
    b, i, j, k = torch.nonzero(active, as_tuple=True)
    rows = volume.permute(0, 2, 3, 4, 1)[b, i, j, k]  # (N, C)
    values = rows @ weight.reshape(O, C).T  # under autocast in its dtype, hence the buffer from it
    out = values.new_zeros(B, X, Y, Z, O).index_put((b, i, j, k), values)
    return out.permute(0, 4, 1, 2, 3)


def sample_fine(volume: Tensor, batch: Tensor, fine_idx: Tensor, fine_shape: Shape3) -> Tensor:
    """Trilinear samples of (B, C, X, Y, Z) at the centres of fine voxels (P, 3) of ``fine_shape`` -> (P, C),
    equal to ``F.interpolate(volume, fine_shape, mode="trilinear", align_corners=False)`` at those voxels."""
    B, C = volume.shape[:2]
    dtype = torch.promote_types(volume.dtype, torch.float32)
    sizes = torch.tensor(fine_shape, dtype=dtype, device=volume.device)
    # normalised [-1, 1] coordinates of the fine centres; grid_sample wants (x=W, y=H, z=D) = (Z, Y, X) order
    norm = (fine_idx.to(dtype) + 0.5) / sizes * 2 - 1
    out: Optional[Tensor] = None
    for bi in range(B):
        sel = batch == bi
        if not bool(sel.any()):
            continue
        g = norm[sel].flip(1).view(1, 1, 1, -1, 3).to(volume.dtype)
        part = F.grid_sample(volume[bi : bi + 1], g, mode="bilinear", align_corners=False, padding_mode="border")[
            0, :, 0, 0
        ].T
        if out is None:  # under autocast grid_sample runs in float32 whatever the volume's dtype
            out = part.new_empty(batch.shape[0], C)
        out[sel] = part
    return volume.new_empty(0, C) if out is None else out


class CascadedOccupancyHead(nn.Module):
    def __init__(self, cfg: HeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        self.stem = nn.Sequential(
            nn.Conv3d(cfg.in_channels, c, 1, bias=False), nn.GroupNorm(max(1, c // 16), c), nn.ReLU(inplace=True)
        )
        self.blocks = nn.Sequential(*[_ResBlock3d(c) for _ in range(cfg.blocks)])
        self.coarse = nn.Conv3d(c, cfg.num_classes, 1)
        self.fine = nn.Sequential(
            nn.Linear(c + cfg.num_classes, cfg.fine_hidden),
            nn.ReLU(inplace=True),
            nn.Linear(cfg.fine_hidden, cfg.fine_hidden),
            nn.ReLU(inplace=True),
            nn.Linear(cfg.fine_hidden, cfg.num_classes),
        )

    def forward(
        self, fused, labels: Optional[Tensor] = None, dense: Optional[bool] = None, active: Optional[Tensor] = None
    ) -> HeadOutput:
        """The fused volume, (B, C_in, X, Y, Z) or a `tacocc.model.fuser.FusedVolume`, (and, in training,
        (B, *label_shape) labels) -> `HeadOutput`.

        ``dense``: build the dense label-grid logits (default: at inference only). ``active``: for a dense
        volume, (B, X, Y, Z) bool, the voxels where it depends on the network (see
        :func:`pointwise_at_active`; default: where it is non-zero). A `FusedVolume` applies the first,
        pointwise, layer from its parts and never builds the dense volume."""
        cfg = self.cfg
        stem_conv, stem_norm, stem_relu = self.stem
        if isinstance(fused, Tensor):
            pre = pointwise_at_active(fused, stem_conv.weight, active)
        else:
            pre = fused.pointwise(stem_conv.weight)
        x = self.blocks(stem_relu(stem_norm(pre)))
        coarse = self.coarse(x)
        r = cfg.cascade_ratio
        coarse_shape: Shape3 = tuple(coarse.shape[2:])  # type: ignore[assignment]
        fine_shape: Shape3 = tuple(s * r for s in coarse_shape)  # type: ignore[assignment]
        with torch.no_grad():
            candidates = (1 - torch.softmax(coarse, 1)[:, EMPTY]) > cfg.empty_threshold
            if labels is not None:
                candidates |= occupied_parents(labels, coarse_shape, r)
            parents = refine_parents(candidates, cfg.max_refine if self.training else 0)
            fine_index = fine_children(parents, r)
        # at the children only: trilinear samples of the coarse features and logits, the same values a
        # full upsampling would give there, without materialising C x (fine grid) floats
        sampled = sample_fine(torch.cat([x, coarse], 1), fine_index[:, 0], fine_index[:, 1:], fine_shape)
        up_at_children = sampled[:, x.shape[1] :]
        fine_logits = up_at_children + self.fine(sampled)
        logits = None
        if (not self.training) if dense is None else dense:
            logits = F.interpolate(coarse, size=fine_shape, mode="trilinear", align_corners=False)
            logits = _write_children(logits, fine_index, fine_logits)
            if fine_shape != tuple(cfg.label_shape):
                logits = F.interpolate(logits, size=tuple(cfg.label_shape), mode="trilinear", align_corners=False)
        return HeadOutput(logits, coarse, fine_index, fine_logits, fine_shape)


def _write_children(dense: Tensor, fine_index: Tensor, fine_logits: Tensor) -> Tensor:
    """(B, K, *fine_shape) with (P, K) written at (P, 4) voxels; differentiable in both."""
    out = dense.permute(0, 2, 3, 4, 1)  # a view: (B, X, Y, Z, K)
    f = fine_index
    out = out.index_put((f[:, 0], f[:, 1], f[:, 2], f[:, 3]), fine_logits.to(out.dtype))  # autocast may differ
    return out.permute(0, 4, 1, 2, 3)
