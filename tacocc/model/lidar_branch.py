"""The lidar branch: multi-sweep points -> dynamic voxels -> a sparse 3D conv encoder -> the lidar volume.

Pipeline (paper section 3: "the denoised point cloud data is voxelized, and a sparse convolutional
neural network extracts voxel features"):

1. The voxels of the *input grid*, every point kept: the cache's, when the batch holds them on this
   grid (prep computes them as below, bit for bit), else :func:`tacocc.ops.voxelize.dynamic_voxelize`
   of the points; :func:`normalize_voxel_features` scales the ``5 + 4`` voxel columns to O(1).
2. A stem ``SubMConv3d`` and ``blocks_per_stage`` residual blocks (two 3x3x3 ``SubMConv3d``) at the
   input grid.
3. ``num_stages`` downsampling stages: a ``SparseConv3d`` of stride 2 in x, y (and in z for the first
   ``z_stride_stages`` stages, stride 1 after), then residual blocks.
4. A per-voxel linear projection to ``out_channels``.

The output grid is the fuser's lidar volume, e.g. ``tiny`` 100 x 100 x 8, ``paper`` 128 x 128 x 16 over
[-50, -50, -5, 50, 50, 3] m. The input grid is the output grid times ``2 ** num_stages`` in x, y and
``2 ** z_stride_stages`` in z. z is halved in the *first* stages, because the output z is small (8, 16)
and the range is only 8 m tall: halving it at every stage would leave 0.8 m input voxels 10x taller
than wide (tiny) or need 128 input layers (paper); with the defaults the input voxels are 0.25 x 0.25 x
0.5 m (tiny) and 0.098 x 0.098 x 0.125 m (paper).

Downsampling kernel: ``down_kernel_size = 2`` (default) is kernel = stride, no padding: the stages tile
the grid, so the output's non-empty voxels are exactly the output voxels that contain points (the
fuser's lidar queries and keys keep their meaning, and the output voxel covers the same metres as the
:class:`GridSpec` cell). ``3`` is SECOND's kernel 3, padding 1 on the strided axes: more overlap, but
the sites grow by up to one voxel towards -x, -y (-z) per stage.

Norm: :class:`SparseBatchNorm`, a ``BatchNorm1d`` over the active voxels of the whole batch (as spconv
networks do; it works at batch size 1, where the statistics come from that sample's voxels). Its
batch statistics are reduced in float64 in a fixed order, so the forward pass is bitwise the same for
any thread count also in training (``torch.nn.BatchNorm1d`` is not: its CPU reduction splits by
thread). ``nn.SyncBatchNorm.convert_sync_batchnorm`` converts it for multi-GPU training.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tacocc.grid import GridSpec, Range6
from tacocc.ops.sparse_conv import SparseConv3d, SparseVoxelTensor, SubMConv3d
from tacocc.ops.voxelize import EXTRA_VOXEL_FEATURES, dynamic_voxelize

from .voxels import Voxels

Shape3 = Tuple[int, int, int]

_STAT_CHUNKS = 64  # fixed split of the batch-norm reductions (see SparseBatchNorm)


@dataclass(frozen=True)
class LidarBranchConfig:
    """The lidar encoder. ``channels[0]`` is the input-grid width, ``channels[i]`` the width after stage i."""

    pc_range: Range6 = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
    out_shape: Shape3 = (100, 100, 8)  # (X, Y, Z) of the output volume
    num_stages: int = 2  # stride-2 stages (x, y); input grid = out_shape * 2 ** num_stages in x, y
    z_stride_stages: int = 1  # the first this-many stages also halve z; input z = out z * 2 ** this
    channels: Tuple[int, ...] = (16, 32, 64)  # num_stages + 1 widths
    out_channels: int = 64
    blocks_per_stage: int = 1  # residual blocks (2 SubMConv3d each) at the input grid and after each stage
    down_kernel_size: int = 2  # 2: kernel = stride (stages tile the grid); 3: SECOND's kernel 3, padding 1
    point_feature_scale: Tuple[float, ...] = (1.0 / 255.0, 2.0)  # point columns after x, y, z: intensity, time lag
    norm_eps: float = 1e-3  # spconv / mmdet3d's BN1d settings
    norm_momentum: float = 0.01

    def __post_init__(self) -> None:
        checks = (
            (
                len(self.out_shape) == 3 and min(self.out_shape) >= 1,
                f"out_shape must be 3 positive ints, got {self.out_shape}",
            ),
            (self.num_stages >= 0, f"num_stages must be >= 0, got {self.num_stages}"),
            (
                0 <= self.z_stride_stages <= self.num_stages,
                f"z_stride_stages must be in [0, num_stages={self.num_stages}], got {self.z_stride_stages}",
            ),
            (
                len(self.channels) == self.num_stages + 1 and min(self.channels, default=0) >= 1,
                f"channels must be num_stages + 1 = {self.num_stages + 1} positive widths, got {self.channels}",
            ),
            (self.out_channels >= 1, f"out_channels must be >= 1, got {self.out_channels}"),
            (self.blocks_per_stage >= 0, f"blocks_per_stage must be >= 0, got {self.blocks_per_stage}"),
            (self.down_kernel_size in (2, 3), f"down_kernel_size must be 2 or 3, got {self.down_kernel_size}"),
        )
        for ok, message in checks:
            if not ok:
                raise ValueError(f"LidarBranchConfig: {message}")
        self.input_grid  # raises when the range does not split into the grid

    @property
    def in_point_features(self) -> int:
        """Columns of an input point: x, y, z and one per ``point_feature_scale`` entry (5 for the cache)."""
        return 3 + len(self.point_feature_scale)

    @property
    def voxel_features(self) -> int:
        """Columns of a voxel after :func:`dynamic_voxelize`: point means, offset xyz, count."""
        return self.in_point_features + EXTRA_VOXEL_FEATURES

    @property
    def input_shape(self) -> Shape3:
        xy, z = 2**self.num_stages, 2**self.z_stride_stages
        X, Y, Z = self.out_shape
        return X * xy, Y * xy, Z * z

    def _grid(self, shape: Shape3) -> GridSpec:
        lo, hi = self.pc_range[:3], self.pc_range[3:]
        return GridSpec(self.pc_range, tuple((hi[a] - lo[a]) / shape[a] for a in range(3)))  # type: ignore[arg-type]

    @property
    def input_grid(self) -> GridSpec:
        return self._grid(self.input_shape)

    @property
    def output_grid(self) -> GridSpec:
        return self._grid(self.out_shape)

    def stage_stride(self, stage: int) -> Shape3:
        return (2, 2, 2 if stage < self.z_stride_stages else 1)


def tiny_lidar_branch() -> LidarBranchConfig:
    """CPU size: 400 x 400 x 16 input voxels (0.25 x 0.25 x 0.5 m) -> 100 x 100 x 8, 64 channels."""
    return LidarBranchConfig()


def paper_lidar_branch() -> LidarBranchConfig:
    """The paper's volume: 1024 x 1024 x 64 input voxels (0.098 x 0.098 x 0.125 m) -> 128 x 128 x 16."""
    return LidarBranchConfig(
        out_shape=(128, 128, 16),
        num_stages=3,
        z_stride_stages=2,
        channels=(16, 32, 64, 128),
        out_channels=128,
        blocks_per_stage=2,
    )


@dataclass
class LidarVolume:
    """The branch's output: features on the non-empty voxels of the output grid.

    coords: (M, 4) int64 ``(batch, x, y, z)`` on ``grid``, unique, sorted; features: (M, C);
    spatial_shape: ``grid.shape``; batch_size: B (samples without points have no rows).
    """

    coords: Tensor
    features: Tensor
    spatial_shape: Shape3
    batch_size: int
    grid: GridSpec = field(repr=False)

    def to_dense(self) -> Tensor:
        """(B, C, X, Y, Z), zero at empty voxels; differentiable in the features."""
        c = self.coords
        dense = self.features.new_zeros((self.batch_size,) + tuple(self.spatial_shape) + (self.features.shape[1],))
        dense = dense.index_put((c[:, 0], c[:, 1], c[:, 2], c[:, 3]), self.features)
        return dense.permute(0, 4, 1, 2, 3).contiguous()

    def centers(self) -> Tensor:
        """(M, 3) voxel centres in metres (lidar frame), in the features' dtype."""
        lo = torch.tensor(self.grid.lower, dtype=torch.float64, device=self.coords.device)
        size = torch.tensor(self.grid.size, dtype=torch.float64, device=self.coords.device)
        dtype = self.features.dtype if self.features.dtype.is_floating_point else torch.float32
        return (lo + (self.coords[:, 1:].double() + 0.5) * size).to(dtype)


def normalize_voxel_features(features: Tensor, grid: GridSpec, point_feature_scale: Sequence[float]) -> Tensor:
    """(V, C + 4) dynamic-voxel features -> the same columns scaled to O(1), as the encoder's input.

    Mean x, y, z -> ``[-1, 1)`` over the range; the other point columns times ``point_feature_scale``
    (intensity / 255, time lag * 2 for the cache); the offsets from the voxel centre -> ``[-0.5, 0.5]``
    in voxels; the count -> ``log(1 + count)`` (counts run from 1 to hundreds near the car).
    """
    C = features.shape[1] - EXTRA_VOXEL_FEATURES
    if C != 3 + len(point_feature_scale):
        raise ValueError(
            f"features must have 3 + {len(point_feature_scale)} + {EXTRA_VOXEL_FEATURES} columns, "
            f"got {features.shape[1]}"
        )
    dev, dt = features.device, features.dtype
    centre = torch.tensor((grid.lower + grid.upper) / 2, device=dev, dtype=dt)
    half = torch.tensor((grid.upper - grid.lower) / 2, device=dev, dtype=dt)
    size = torch.tensor(grid.size, device=dev, dtype=dt)
    scale = torch.tensor(tuple(point_feature_scale), device=dev, dtype=dt)
    return torch.cat(
        [
            (features[:, :3] - centre) / half,
            features[:, 3:C] * scale,
            features[:, C : C + 3] / size,
            torch.log1p(features[:, C + 3 :]),
        ],
        dim=1,
    )


def _column_sums(x: Tensor) -> Tensor:
    """(N, C) -> (C,) sums in a fixed order: ``_STAT_CHUNKS`` partial sums of equal length, then their sum.

    Why: each partial sum is one output of the (chunks, C) reduction and so runs on one thread; a plain
    ``sum(0)`` with few columns may split rows across threads, and its rounding then depends on how many.
    """
    n = x.shape[0]
    chunk = max(1, -(-n // _STAT_CHUNKS))
    pad = chunk * _STAT_CHUNKS - n
    if pad:
        x = torch.cat([x, x.new_zeros(pad, x.shape[1])])
    return x.reshape(_STAT_CHUNKS, chunk, x.shape[1]).sum(1).sum(0)


class SparseBatchNorm(nn.BatchNorm1d):
    """``BatchNorm1d`` on the (N, C) features of the active voxels, with thread-independent statistics.

    Same parameters, buffers and running-average rule as ``nn.BatchNorm1d`` (so checkpoints and
    ``convert_sync_batchnorm`` work). In training the mean and biased variance are two-pass float64 sums
    in a fixed order; the running variance takes the unbiased one and is left alone for N < 2 (where
    ``nn.BatchNorm1d`` raises: a lone voxel normalises to ``bias``). Zero rows pass through.
    """

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 2 or x.shape[1] != self.num_features:
            raise ValueError(f"SparseBatchNorm expects (N, {self.num_features}), got {tuple(x.shape)}")
        if x.shape[0] == 0:
            return x
        if not self.training and self.track_running_stats:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        n = x.shape[0]
        x64 = x.double()
        mean = _column_sums(x64) / n
        var = _column_sums((x64 - mean) ** 2) / n
        if self.training and self.track_running_stats and n > 1:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
                self.running_mean.mul_(1 - m).add_(mean.detach().to(self.running_mean.dtype), alpha=m)
                unbiased = var.detach() * (n / (n - 1))
                self.running_var.mul_(1 - m).add_(unbiased.to(self.running_var.dtype), alpha=m)
        inv_std = torch.rsqrt(var + self.eps).to(x.dtype)
        out = (x - mean.to(x.dtype)) * inv_std
        if self.affine:
            out = out * self.weight + self.bias
        return out


class _ConvNormReLU(nn.Module):
    def __init__(self, conv: nn.Module, channels: int, cfg: LidarBranchConfig) -> None:
        super().__init__()
        self.conv = conv
        self.norm = SparseBatchNorm(channels, eps=cfg.norm_eps, momentum=cfg.norm_momentum)

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        y = self.conv(x)
        return y.replace_features(F.relu(self.norm(y.features)))


class _ResidualBlock(nn.Module):
    """SubM 3x3x3 -> norm -> ReLU -> SubM 3x3x3 -> norm, plus the input, ReLU (spconv's SparseBasicBlock)."""

    def __init__(self, channels: int, cfg: LidarBranchConfig) -> None:
        super().__init__()
        self.conv1 = SubMConv3d(channels, channels, 3, bias=False)
        self.norm1 = SparseBatchNorm(channels, eps=cfg.norm_eps, momentum=cfg.norm_momentum)
        self.conv2 = SubMConv3d(channels, channels, 3, bias=False)
        self.norm2 = SparseBatchNorm(channels, eps=cfg.norm_eps, momentum=cfg.norm_momentum)

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        y = self.conv1(x)
        y = y.replace_features(F.relu(self.norm1(y.features)))
        y = self.conv2(y)
        return y.replace_features(F.relu(self.norm2(y.features) + x.features))


def _down_conv(c_in: int, c_out: int, stride: Shape3, kernel_size: int) -> SparseConv3d:
    if kernel_size == 2:
        return SparseConv3d(c_in, c_out, stride, stride=stride, bias=False)
    kernel = tuple(3 if s == 2 else 1 for s in stride)
    padding = tuple(1 if s == 2 else 0 for s in stride)
    return SparseConv3d(c_in, c_out, kernel, stride=stride, padding=padding, bias=False)


class LidarBranch(nn.Module):
    """Points (or cached voxels) of B samples -> :class:`LidarVolume` on ``config.output_grid`` with
    ``config.out_channels``."""

    def __init__(self, config: Optional[LidarBranchConfig] = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else tiny_lidar_branch()
        ch = cfg.channels
        self.stem = _ConvNormReLU(SubMConv3d(cfg.voxel_features, ch[0], 3, bias=False), ch[0], cfg)
        self.levels = nn.ModuleList()
        for level in range(cfg.num_stages + 1):
            layers = []
            if level > 0:
                down = _down_conv(ch[level - 1], ch[level], cfg.stage_stride(level - 1), cfg.down_kernel_size)
                layers.append(_ConvNormReLU(down, ch[level], cfg))
            layers.extend(_ResidualBlock(ch[level], cfg) for _ in range(cfg.blocks_per_stage))
            self.levels.append(nn.Sequential(*layers))
        self.project = nn.Linear(ch[-1], cfg.out_channels, bias=False)
        self.project_norm = SparseBatchNorm(cfg.out_channels, eps=cfg.norm_eps, momentum=cfg.norm_momentum)

    def voxelize(self, points: Optional[Sequence[Tensor]] = None, voxels: Optional[Voxels] = None) -> SparseVoxelTensor:
        """The encoder's input: normalised voxels on ``config.input_grid``: ``voxels`` (the cache's) when
        they lie on that grid, else the dynamic voxels of ``points`` (the same features from the same points)."""
        cfg = self.config
        w = self.project.weight
        if voxels is not None and voxels.grid == cfg.input_grid:
            if voxels.features.shape[1] != cfg.voxel_features:
                raise ValueError(
                    f"LidarBranch: cached voxels have {voxels.features.shape[1]} feature columns, "
                    f"the branch takes {cfg.voxel_features}"
                )
            coords, feats, batch_size = (
                voxels.coords.to(w.device),
                voxels.features.to(w.device, w.dtype),
                voxels.batch_size,
            )
        elif points is None:
            where = "no voxels" if voxels is None else f"voxels on {voxels.grid}, not its input grid {cfg.input_grid}"
            raise ValueError(f"LidarBranch: the batch has {where}, and no points to voxelize")
        else:
            coords, feats, batch_size = self._dynamic_voxels(points)
        feats = normalize_voxel_features(feats, cfg.input_grid, cfg.point_feature_scale)
        return SparseVoxelTensor(feats, coords, cfg.input_shape, batch_size)

    def _dynamic_voxels(self, points: Sequence[Tensor]) -> Tuple[Tensor, Tensor, int]:
        cfg = self.config
        if isinstance(points, Tensor) or len(points) == 0:
            raise ValueError(
                "LidarBranch: points must be a non-empty sequence of (N_i, "
                f"{cfg.in_point_features}) tensors, one per sample"
            )
        for i, p in enumerate(points):
            if not isinstance(p, Tensor) or p.dim() != 2 or p.shape[1] != cfg.in_point_features:
                shape = tuple(p.shape) if isinstance(p, Tensor) else type(p).__name__
                raise ValueError(
                    f"LidarBranch: points[{i}] must be (N, {cfg.in_point_features}) "
                    f"[x, y, z, intensity, time_lag], got {shape}"
                )
        w = self.project.weight
        coords, feats, _ = dynamic_voxelize([p.to(device=w.device, dtype=w.dtype) for p in points], cfg.input_grid)
        return coords, feats, len(points)

    def forward(self, points: Optional[Sequence[Tensor]] = None, voxels: Optional[Voxels] = None) -> LidarVolume:
        """``points`` B x (N_i, 5), or the batch's cached ``voxels`` (taken when on the input grid)."""
        cfg = self.config
        x = self.voxelize(points, voxels)
        if x.coords.shape[0] == 0:  # no point in range in the whole batch
            feats = x.features.new_zeros(0, cfg.out_channels)
            return LidarVolume(x.coords, feats, cfg.out_shape, x.batch_size, cfg.output_grid)
        x = self.stem(x)
        for level in self.levels:
            x = level(x)
        feats = F.relu(self.project_norm(self.project(x.features)))
        shape: Shape3 = tuple(x.spatial_shape)  # type: ignore[assignment]
        return LidarVolume(x.coords, feats, shape, x.batch_size, cfg.output_grid)
