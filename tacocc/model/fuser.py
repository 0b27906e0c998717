"""The target-adaptive bidirectional fuser (paper Sec. 3.1, Formulas 4-7 and 44).

Both modalities live on the same fusion volume. For every non-empty image voxel (a query), the fuser
picks k (`dynamic_k`), retrieves its k nearest non-empty lidar voxels (exact kNN on the grid, no N x M
distance matrix), pads the slots past k with zeros, and maps the stacked keys through Linear + sigmoid to
per-channel weights omega_I; symmetrically for lidar queries against image keys. The output is
``Concat(F_I, F_L, F_I * omega_I, F_L * omega_L)`` (4C channels), zero where a voxel is not a query.

Modes (the paper's ablations): ``none`` (``Concat(F_I, F_L)``), ``fixed`` (every query uses ``fixed_k``),
``dynamic`` (k chosen per query).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import torch
from torch import Tensor, nn

from ..ops.knn import knn_voxels
from .dynamic_k import KSelector, neighbour_mask

FUSION_MODES = ("none", "fixed", "dynamic")


@dataclass(frozen=True)
class FuserConfig:
    channels: int = 32  # C of each modality
    mode: str = "dynamic"
    k_candidates: Tuple[int, ...] = (1, 2, 3, 4)
    fixed_k: int = 4
    k_mode: str = "expectation"  # or "onehot" (see dynamic_k)
    gumbel_tau: float = 1.0
    hidden: int = 64

    def __post_init__(self) -> None:
        if self.mode not in FUSION_MODES:
            raise ValueError(f"fusion mode must be one of {FUSION_MODES}, got {self.mode!r}")
        if self.fixed_k < 1:
            raise ValueError(f"fixed_k must be >= 1, got {self.fixed_k}")

    @property
    def out_channels(self) -> int:
        return 2 * self.channels if self.mode == "none" else 4 * self.channels


@dataclass
class FusedVolume:
    features: Tensor  # (B, C_out, X, Y, Z)
    k_image: Optional[Tensor]  # (N_I,) k chosen per image query (float, integer-valued), None for 'none'
    k_lidar: Optional[Tensor]  # (N_L,)
    image_queries: Tensor  # (N_I, 4) b, x, y, z
    lidar_queries: Tensor  # (N_L, 4)

    def active(self) -> Tensor:
        """(B, X, Y, Z) bool: the voxels where ``features`` depend on the network (a query of either
        modality); everywhere else they are constant zeros."""
        f = self.features
        mask = torch.zeros((f.shape[0], *f.shape[2:]), dtype=torch.bool, device=f.device)
        for q in (self.image_queries, self.lidar_queries):
            mask[q[:, 0], q[:, 1], q[:, 2], q[:, 3]] = True
        return mask


def gather_neighbours(features: Tensor, idx: Tensor) -> Tensor:
    """(M, C) key features and (N, K) rows (-1 = none) -> (N, K, C), zeros where -1."""
    if features.shape[0] == 0:  # the other modality is empty in the whole batch
        return features.new_zeros(idx.shape[0], idx.shape[1], features.shape[1])
    safe = idx.clamp(min=0)
    out = features[safe.reshape(-1)].reshape(idx.shape[0], idx.shape[1], features.shape[1])
    return out * (idx >= 0).unsqueeze(-1).to(out.dtype)


def directional_weights(query_feat: Tensor, key_feat: Tensor, nn_idx: Tensor, k: Tensor, linear: nn.Linear) -> Tensor:
    """omega for one direction: (N, C) queries, (M, C) keys, (N, K_max) neighbour rows, (N,) k ->
    (N, C) = sigmoid(Linear(Padding(Concat(N_i^0 .. N_i^{k_i - 1})))) with the slots past k zeroed."""
    keys = gather_neighbours(key_feat, nn_idx)  # (N, K, C)
    keys = keys * neighbour_mask(k, nn_idx.shape[1]).unsqueeze(-1)
    return torch.sigmoid(linear(keys.flatten(1)))


def _active(volume: Tensor, occupied: Tensor) -> Tuple[Tensor, Tensor]:
    """Dense (B, C, X, Y, Z) + (B, X, Y, Z) bool -> (N, 4) coords and (N, C) features of occupied voxels."""
    coords = torch.nonzero(occupied, as_tuple=False)
    feats = volume.permute(0, 2, 3, 4, 1)[occupied]
    return coords, feats


def _scatter(coords: Tensor, feats: Tensor, shape: Tuple[int, ...]) -> Tensor:
    """(N, 4) coords and (N, C) features -> dense (B, C, X, Y, Z), zero elsewhere."""
    B, C, X, Y, Z = shape
    out = feats.new_zeros(B, X, Y, Z, C)
    out[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    return out.permute(0, 4, 1, 2, 3)


class AdaptiveFuser(nn.Module):
    def __init__(self, cfg: FuserConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        k_max = max(cfg.k_candidates) if cfg.mode == "dynamic" else cfg.fixed_k
        self.k_max = k_max
        if cfg.mode != "none":
            self.weight_image = nn.Linear(k_max * c, c)
            self.weight_lidar = nn.Linear(k_max * c, c)
        if cfg.mode == "dynamic":
            self.k_image = KSelector(c, cfg.k_candidates, cfg.hidden, cfg.gumbel_tau, cfg.k_mode)
            self.k_lidar = KSelector(c, cfg.k_candidates, cfg.hidden, cfg.gumbel_tau, cfg.k_mode)

    def forward(self, image: Tensor, image_occupied: Tensor, lidar: Tensor, lidar_occupied: Tensor) -> FusedVolume:
        """Dense image and lidar volumes (B, C, X, Y, Z) with their non-empty masks (B, X, Y, Z)."""
        if image.shape != lidar.shape:
            raise ValueError(f"image and lidar volumes must have one shape, got {tuple(image.shape)} and {tuple(lidar.shape)}")
        ci, fi = _active(image, image_occupied)
        cl, fl = _active(lidar, lidar_occupied)
        if self.cfg.mode == "none":
            return FusedVolume(torch.cat([image, lidar], 1), None, None, ci, cl)
        grid = tuple(image.shape[2:])
        B = image.shape[0]
        # neighbour search is integer work: no gradient, and the same for both passes of a query
        with torch.no_grad():
            nn_i, _ = knn_voxels(ci, cl, self.k_max, grid, batch_size=B)
            nn_l, _ = knn_voxels(cl, ci, self.k_max, grid, batch_size=B)
        if self.cfg.mode == "dynamic":
            k_i, k_l = self.k_image(fi), self.k_lidar(fl)
        else:
            k_i = fi.new_full((fi.shape[0],), float(self.cfg.fixed_k))
            k_l = fl.new_full((fl.shape[0],), float(self.cfg.fixed_k))
        w_i = directional_weights(fi, fl, nn_i, k_i, self.weight_image)
        w_l = directional_weights(fl, fi, nn_l, k_l, self.weight_lidar)
        weighted_i = _scatter(ci, fi * w_i, image.shape)
        weighted_l = _scatter(cl, fl * w_l, lidar.shape)
        return FusedVolume(torch.cat([image, lidar, weighted_i, weighted_l], 1), k_i, k_l, ci, cl)
