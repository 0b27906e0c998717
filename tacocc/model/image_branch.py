"""The image branch (paper Sec. 3): ResNet + FPN on each camera, a depth net, and an LSS view transform
that pools the camera features into a 3D volume in the lidar frame.

Per camera: ImageNet-normalised image -> ResNet levels ``backbone_levels`` -> FPN -> every FPN output
resized to the feature stride (finer levels by average pooling, coarser ones bilinearly) and
concatenated -> depth net (3x3 conv, BN, ReLU, 1x1 conv) -> ``D`` depth logits and ``C`` context
channels per feature pixel -> softmax over ``D`` -> :func:`tacocc.ops.lss.voxel_pool` of the frustum
points of :func:`tacocc.ops.lss.frustum_points`. Using every FPN output (rather than picking one)
leaves no parameter without a gradient, which DistributedDataParallel needs.

Presets: :func:`tiny_image_branch` (CPU: ResNet-18, 144 x 256 images, depth bins 1..50 m at 1 m,
100 x 100 x 8 volume) and :func:`paper_image_branch` (ResNet-101, 896 x 1600, 1..60 m at 0.5 m,
128 x 128 x 16). The paper states the backbone, the LSS transform and the volume size; bins, channel
widths and frozen stages are our choice (LSS / BEVDepth-like values).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tacocc.grid import GridSpec, Range6, Vec3
from tacocc.model.fpn import FPN
from tacocc.model.resnet import ResNet, load_backbone_weights
from tacocc.ops.lss import DEFAULT_MAX_VALUES, depth_bins, frustum_points, lidar_depth_targets, voxel_pool

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ImageBranchConfig:
    """The image branch. Defaults are the ``tiny`` preset.

    ``image_size`` (H, W) must be a multiple of ``feature_stride`` (a power of two, 4..32); the depth bins
    are :func:`tacocc.ops.lss.depth_bins` ``(depth_min, depth_max, depth_step)``; the volume is
    ``GridSpec(pc_range, voxel_size)`` in the lidar frame. ``backbone_weights`` is a local torchvision
    ``.pth`` loaded at construction (never downloaded). ``pool_max_values`` bounds the
    ``(frustum points x context channels)`` products formed at once by the pooling.
    """

    image_size: Tuple[int, int] = (144, 256)
    backbone_depth: int = 18
    backbone_levels: Tuple[int, ...] = (4, 5)
    frozen_stages: int = -1
    norm_eval: bool = False
    backbone_weights: Optional[str] = None
    neck_channels: int = 64
    feature_stride: int = 16
    depth_net_channels: int = 64
    context_channels: int = 32
    depth_min: float = 1.0
    depth_max: float = 50.0
    depth_step: float = 1.0
    pc_range: Range6 = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
    voxel_size: Vec3 = (1.0, 1.0, 1.0)
    pool_max_values: int = DEFAULT_MAX_VALUES

    def __post_init__(self) -> None:
        if self.backbone_depth not in (18, 34, 50, 101, 152):
            raise ValueError(f"backbone_depth must be 18, 34, 50, 101 or 152, got {self.backbone_depth}")
        levels = tuple(self.backbone_levels)
        if not levels or any(lv not in (2, 3, 4, 5) for lv in levels) or list(levels) != sorted(set(levels)):
            raise ValueError(f"backbone_levels must be increasing levels from (2, 3, 4, 5), got {levels}")
        if self.feature_stride not in (4, 8, 16, 32):
            raise ValueError(f"feature_stride must be 4, 8, 16 or 32, got {self.feature_stride}")
        h, w = self.image_size
        if h <= 0 or w <= 0 or h % self.feature_stride or w % self.feature_stride:
            raise ValueError(
                f"image_size {self.image_size} must be positive multiples of feature_stride {self.feature_stride}"
            )
        for name in ("neck_channels", "depth_net_channels", "context_channels", "pool_max_values"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.num_depth_bins < 2:
            raise ValueError(
                f"depth bins ({self.depth_min}, {self.depth_max}, {self.depth_step}) give fewer than 2 bins"
            )
        self.grid  # noqa: B018 - GridSpec validates the range and voxel size

    @property
    def grid(self) -> GridSpec:
        """The volume's grid (lidar frame)."""
        return GridSpec(tuple(self.pc_range), tuple(self.voxel_size))  # type: ignore[arg-type]

    @property
    def feature_hw(self) -> Tuple[int, int]:
        """(Hf, Wf) of the depth / context maps."""
        return self.image_size[0] // self.feature_stride, self.image_size[1] // self.feature_stride

    def depth_bins(self) -> Tensor:
        """(D,) bin centres in metres."""
        return depth_bins(self.depth_min, self.depth_max, self.depth_step)

    @property
    def num_depth_bins(self) -> int:
        return int(self.depth_bins().numel())


def tiny_image_branch(**overrides) -> ImageBranchConfig:
    """CPU size: ResNet-18, 144 x 256 images -> 9 x 16 features, 50 bins (1..50 m), 100 x 100 x 8 volume."""
    return replace(ImageBranchConfig(), **overrides)


def paper_image_branch(**overrides) -> ImageBranchConfig:
    """The published setting: ResNet-101, 896 x 1600 -> 56 x 100 features, 119 bins (1..60 m at 0.5 m),
    a 128 x 128 x 16 volume over [-50, -50, -5, 50, 50, 3] m (0.78125 x 0.78125 x 0.5 m voxels)."""
    cfg = ImageBranchConfig(
        image_size=(896, 1600),
        backbone_depth=101,
        backbone_levels=(4, 5),
        frozen_stages=1,
        norm_eval=True,
        neck_channels=256,
        feature_stride=16,
        depth_net_channels=256,
        context_channels=64,
        depth_min=1.0,
        depth_max=60.0,
        depth_step=0.5,
        pc_range=(-50.0, -50.0, -5.0, 50.0, 50.0, 3.0),
        voxel_size=(100 / 128, 100 / 128, 0.5),
    )
    return replace(cfg, **overrides)


@dataclass
class ImageVolume:
    """The image branch's output.

    features: (B, C, X, Y, Z) pooled context; occupied: (B, X, Y, Z) bool, voxels that received frustum
    mass (at least one frustum point); depth_logits: (B, N, D, Hf, Wf) before the softmax.
    """

    features: Tensor
    occupied: Tensor
    depth_logits: Tensor


def merge_levels(feats: Sequence[Tensor], size: Tuple[int, int]) -> Tensor:
    """[(M, C_l, H_l, W_l)] -> (M, sum C_l, *size): finer maps average-pooled, coarser ones bilinear."""
    out = []
    for f in feats:
        if tuple(f.shape[-2:]) == tuple(size):
            out.append(f)
        elif f.shape[-2] >= size[0] and f.shape[-1] >= size[1]:
            out.append(F.adaptive_avg_pool2d(f, size))
        else:
            out.append(F.interpolate(f, size=size, mode="bilinear", align_corners=False))
    return torch.cat(out, dim=1)


class ImageBranch(nn.Module):
    """Six cameras -> an :class:`ImageVolume` on ``config.grid``."""

    def __init__(self, config: ImageBranchConfig) -> None:
        super().__init__()
        self.config = config
        self.grid = config.grid
        self.backbone = ResNet(
            config.backbone_depth,
            out_levels=config.backbone_levels,
            frozen_stages=config.frozen_stages,
            norm_eval=config.norm_eval,
        )
        self.neck = FPN(self.backbone.out_channels, config.neck_channels)
        bins = config.depth_bins()
        self.num_bins = int(bins.numel())
        in_ch = config.neck_channels * len(config.backbone_levels)
        self.depth_net = nn.Sequential(
            nn.Conv2d(in_ch, config.depth_net_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(config.depth_net_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(config.depth_net_channels, self.num_bins + config.context_channels, 1),
        )
        self.register_buffer("depth_bins", bins, persistent=False)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if config.backbone_weights is not None:
            self.load_backbone_weights(config.backbone_weights)

    def load_backbone_weights(self, path: str) -> List[str]:
        """Loads a local torchvision ResNet checkpoint into the backbone (see
        :func:`tacocc.model.resnet.load_backbone_weights`: a clear ``DataError`` on a bad file)."""
        return load_backbone_weights(self.backbone, path)

    def _check_inputs(self, images: Tensor, lidar_to_image: Tensor) -> None:
        if images.dim() != 5 or images.shape[2] != 3 or not images.is_floating_point():
            raise ValueError(f"images must be float (B, N, 3, H, W), got {tuple(images.shape)} {images.dtype}")
        if tuple(images.shape[-2:]) != tuple(self.config.image_size):
            raise ValueError(
                f"images are {tuple(images.shape[-2:])}, the branch is configured for "
                f"image_size {tuple(self.config.image_size)}"
            )
        if tuple(lidar_to_image.shape) != (images.shape[0], images.shape[1], 4, 4):
            raise ValueError(
                f"lidar_to_image must be {(images.shape[0], images.shape[1], 4, 4)}, got {tuple(lidar_to_image.shape)}"
            )

    def forward(self, images: Tensor, lidar_to_image: Tensor) -> ImageVolume:
        """images: (B, N, 3, H, W) RGB in [0, 1]; lidar_to_image: (B, N, 4, 4) -> :class:`ImageVolume`."""
        self._check_inputs(images, lidar_to_image)
        B, N, _, H, W = images.shape
        hf, wf = self.config.feature_hw
        x = (images.reshape(B * N, 3, H, W) - self.mean) / self.std
        feats = merge_levels(self.neck(self.backbone(x)), (hf, wf))
        out = self.depth_net(feats)  # (B*N, D + C, Hf, Wf)
        D = self.num_bins
        logits = out[:, :D].reshape(B, N, D, hf, wf)
        context = out[:, D:].reshape(B, N, -1, hf, wf)
        points = frustum_points(lidar_to_image.to(torch.float32), (hf, wf), (H, W), self.depth_bins)
        volume, hits = voxel_pool(
            points, logits.softmax(dim=2), context, self.grid, max_values=self.config.pool_max_values
        )
        return ImageVolume(features=volume, occupied=hits > 0, depth_logits=logits)

    def depth_targets(self, points_list: Sequence[Tensor], lidar_to_image: Tensor) -> Tensor:
        """(B, N, Hf, Wf) long depth-bin targets (-1: none) for ``depth_logits`` from lidar-frame points;
        see :func:`tacocc.ops.lss.lidar_depth_targets`."""
        return lidar_depth_targets(
            points_list, lidar_to_image, self.config.feature_hw, self.config.image_size, self.depth_bins
        )


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (``trainable_only``: those with ``requires_grad``)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


__all__ = [
    "ImageBranchConfig",
    "ImageBranch",
    "ImageVolume",
    "merge_levels",
    "tiny_image_branch",
    "paper_image_branch",
    "count_parameters",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
]
