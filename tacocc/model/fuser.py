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

import functools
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
    """The fuser's output, kept as its parts: the two dense volumes and the weighted query rows.

    ``features`` is the dense ``Concat(F_I, F_L, F_I * omega_I, F_L * omega_L)`` (B, 4C, X, Y, Z) (``none``
    mode: ``Concat(F_I, F_L)``), built on first use; :meth:`pointwise` applies a 1x1x1 convolution to it
    from the parts, without building it (the head's first layer: 4C channels at every voxel, of which
    only the queries' are non-zero)."""

    image: Tensor  # (B, C, X, Y, Z) F_I, zero outside image_queries
    lidar: Tensor  # (B, C, X, Y, Z) F_L, zero outside lidar_queries
    image_rows: Tensor  # (N_I, C) F_I at image_queries
    lidar_rows: Tensor  # (N_L, C) F_L at lidar_queries
    weighted_image: Optional[Tensor]  # (N_I, C) F_I * omega_I; None for 'none'
    weighted_lidar: Optional[Tensor]  # (N_L, C) F_L * omega_L
    k_image: Optional[Tensor]  # (N_I,) k per image query (float, integer-valued; fixed_k in 'fixed'), None for 'none'
    k_lidar: Optional[Tensor]  # (N_L,)
    image_queries: Tensor  # (N_I, 4) b, x, y, z
    lidar_queries: Tensor  # (N_L, 4)

    @functools.cached_property
    def features(self) -> Tensor:
        """(B, C_out, X, Y, Z) dense."""
        parts = [self.image, self.lidar]
        if self.weighted_image is not None:
            parts += [
                _scatter(self.image_queries, self.weighted_image, self.image.shape),
                _scatter(self.lidar_queries, self.weighted_lidar, self.lidar.shape),
            ]
        return torch.cat(parts, 1)

    @property
    def out_channels(self) -> int:
        return self.image.shape[1] * (2 if self.weighted_image is None else 4)

    def pointwise(self, weight: Tensor) -> Tensor:
        """``F.conv3d(features, weight)`` for a bias-free (O, C_out, 1, 1, 1) weight -> (B, O, X, Y, Z), from
        the parts: per image query ``W_I F_I + W_wI (F_I omega_I)``, per lidar query ``W_L F_L + W_wL
        (F_L omega_L)``, summed where a voxel is both, zero elsewhere (as the convolution of the zeros there)."""
        O = weight.shape[0]
        C = self.image.shape[1]
        w = weight.reshape(O, -1)
        if w.shape[1] != self.out_channels:
            raise ValueError(f"weight takes {w.shape[1]} channels, the fused volume has {self.out_channels}")
        rows_i = self.image_rows @ w[:, :C].T
        rows_l = self.lidar_rows @ w[:, C : 2 * C].T
        if self.weighted_image is not None:
            rows_i = rows_i + self.weighted_image @ w[:, 2 * C : 3 * C].T
            rows_l = rows_l + self.weighted_lidar @ w[:, 3 * C :].T
        B, _, X, Y, Z = self.image.shape
        qi, ql = self.image_queries, self.lidar_queries
        out = rows_i.new_zeros(B, X, Y, Z, O)
        out = out.index_put((qi[:, 0], qi[:, 1], qi[:, 2], qi[:, 3]), rows_i)
        # a voxel holds at most one lidar row: one addition each, the same in any order
        out = out.index_put((ql[:, 0], ql[:, 1], ql[:, 2], ql[:, 3]), rows_l.to(out.dtype), accumulate=True)
        return out.permute(0, 4, 1, 2, 3)

    def active(self) -> Tensor:
        """(B, X, Y, Z) bool: the voxels where ``features`` depend on the network (a query of either
        modality); everywhere else they are constant zeros."""
        f = self.image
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
            raise ValueError(
                f"image and lidar volumes must have one shape, got {tuple(image.shape)} and {tuple(lidar.shape)}"
            )
        ci, fi = _active(image, image_occupied)
        cl, fl = _active(lidar, lidar_occupied)
        if self.cfg.mode == "none":
            return FusedVolume(image, lidar, fi, fl, None, None, None, None, ci, cl)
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
        return FusedVolume(image, lidar, fi, fl, fi * w_i, fl * w_l, k_i, k_l, ci, cl)
