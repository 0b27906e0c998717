"""From cache samples (`tacocc.cache.CacheDataset`) to a model batch, and back to devices."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from .voxels import Voxels, collate_voxels


@dataclass
class Batch:
    images: Tensor  # (B, N, 3, H, W) float in [0, 1]
    lidar_to_image: Tensor  # (B, N, 4, 4) float32
    # B x (Ni, 5) float32 in the labels' frame; None when the loader did not read them (the lidar branch takes
    # ``voxels``, and neither depth supervision nor the rendering module is on)
    points: Optional[List[Tensor]]
    labels: Optional[Tensor] = None  # (B, X, Y, Z) int64, 255 ignore
    sky_masks: Optional[Tensor] = None  # (B, N, H, W) bool
    tokens: List[str] = field(default_factory=list)
    target_scene: List[str] = field(default_factory=list)
    visibility: Dict[str, Tensor] = field(default_factory=dict)  # Occ3D: "camera" / "lidar" -> (B, X, Y, Z) bool
    voxels: Optional[Voxels] = None  # the cached lidar voxels, when the loader read them

    def to(self, device: torch.device) -> "Batch":
        return Batch(
            self.images.to(device, non_blocking=True),
            self.lidar_to_image.to(device),
            None if self.points is None else [p.to(device) for p in self.points],
            None if self.labels is None else self.labels.to(device),
            None if self.sky_masks is None else self.sky_masks.to(device),
            list(self.tokens),
            list(self.target_scene),
            {k: v.to(device) for k, v in self.visibility.items()},
            None if self.voxels is None else self.voxels.to(device),
        )

    @property
    def size(self) -> int:
        return self.images.shape[0]


def collate(samples: Sequence[Dict[str, object]]) -> Batch:
    """Decoded cache samples (numpy, see `tacocc.cache.dataset.decode_row`) -> a `Batch`; the points and the
    voxels when the samples hold them."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    images = torch.from_numpy(np.stack([s["images"] for s in samples])).permute(0, 1, 4, 2, 3).float().div_(255.0)
    l2i = torch.from_numpy(np.stack([s["lidar_to_image"] for s in samples]).astype(np.float32))
    points = (
        [torch.from_numpy(np.array(s["points"], dtype=np.float32)) for s in samples]  # copy: buffers are read-only
        if all("points" in s for s in samples)
        else None
    )
    labels = (
        torch.from_numpy(np.stack([s["labels"] for s in samples]).astype(np.int64)) if "labels" in samples[0] else None
    )
    sky = torch.from_numpy(np.stack([s["sky_masks"] for s in samples])) if "sky_masks" in samples[0] else None
    visibility = {
        name: torch.from_numpy(np.stack([s[f"mask_{name}"] for s in samples]))
        for name in ("camera", "lidar")
        if all(f"mask_{name}" in s for s in samples)
    }
    return Batch(
        images,
        l2i,
        points,
        labels,
        sky,
        [str(s["sample_token"]) for s in samples],
        [str(s.get("target_scene", "")) for s in samples],
        visibility,
        collate_voxels(samples),
    )
