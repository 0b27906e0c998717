"""TACOcc: image branch + lidar branch -> adaptive fuser -> [rendering module, training only] -> head.

The rendering module (paper Sec. 3.2) plugs in between the fuser and the head through
``TACOcc.rendering``: a module called in training with the fused volume and the batch, returning its
losses; ``None`` (the default) skips it, and inference never calls it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional

import torch
from torch import Tensor, nn

from .batch import Batch
from .config import TACOccConfig
from .fuser import AdaptiveFuser, FusedVolume
from .head import CascadedOccupancyHead, HeadOutput
from .image_branch import ImageBranch, ImageVolume
from .lidar_branch import LidarBranch, LidarVolume


@dataclass
class TACOccOutput:
    logits: Optional[Tensor]  # (B, 17, X, Y, Z) on the label grid; in training only when the head is asked for it
    head: HeadOutput
    fused: FusedVolume
    image: ImageVolume
    lidar: LidarVolume
    extra_losses: Dict[str, Tensor] = field(default_factory=dict)  # from the rendering module, in training

    def predictions(self) -> Tensor:
        """(B, X, Y, Z) uint8 class per voxel."""
        if self.logits is None:
            raise ValueError("no dense logits: the model ran in training mode (call model.eval() to predict)")
        return self.logits.argmax(1).to(torch.uint8)

    def chosen_k(self, sample: int) -> Optional[Tensor]:
        """The k chosen for every query of one sample (image and lidar queries), or None without dynamic k."""
        f = self.fused
        if f.k_image is None:
            return None
        ki = f.k_image[f.image_queries[:, 0] == sample]
        kl = f.k_lidar[f.lidar_queries[:, 0] == sample]
        return torch.cat([ki, kl]).detach().round().long()


def lidar_occupancy(lidar: LidarVolume) -> Tensor:
    """(B, X, Y, Z) bool: the lidar branch's non-empty voxels."""
    mask = torch.zeros((lidar.batch_size, *lidar.spatial_shape), dtype=torch.bool, device=lidar.features.device)
    c = lidar.coords
    mask[c[:, 0], c[:, 1], c[:, 2], c[:, 3]] = True
    return mask


class TACOcc(nn.Module):
    def __init__(self, cfg: TACOccConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.image = ImageBranch(cfg.image)
        self.lidar = LidarBranch(cfg.lidar)
        self.fuser = AdaptiveFuser(cfg.fuser)
        self.head = CascadedOccupancyHead(cfg.head)
        self.rendering: Optional[nn.Module] = None
        if cfg.rendering is not None and cfg.rendering.enabled:
            from .rendering import RenderingModule

            self.rendering = RenderingModule(cfg.rendering, cfg.fuser.out_channels)

    def forward(self, batch: Batch) -> TACOccOutput:
        image = self.image(batch.images, batch.lidar_to_image)
        lidar = self.lidar(batch.points, batch.voxels)
        fused = self.fuser(image.features, image.occupied, lidar.to_dense(), lidar_occupancy(lidar))
        extra: Dict[str, Tensor] = {}
        if self.training and self.rendering is not None:
            extra = self.rendering(fused, batch, lidar)
        head = self.head(fused, batch.labels if self.training else None)
        return TACOccOutput(head.logits, head, fused, image, lidar, extra)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
