"""`Voxels`: the lidar voxels of a batch as prep cached them, in the form the lidar branch voxelizes to.

Prep voxelizes every keyframe on the preset's lidar input grid with the features
`tacocc.ops.voxelize.dynamic_voxelize` computes (`tacocc_prep.lidar.voxelize`, bit for bit), so the
lidar branch takes them as they are when their grid is its input grid, and voxelizes the points only
for a batch without them (a user's own sweeps, a cache built for another grid).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from ..grid import GridSpec


@dataclass
class Voxels:
    """coords: (V, 4) int64 ``(batch, x, y, z)`` on ``grid``, unique, sorted; features: (V, C + 4) float32
    (mean point columns, mean x, y, z minus the voxel centre, count: `dynamic_voxelize`'s); batch_size: B."""

    coords: Tensor
    features: Tensor
    grid: GridSpec
    batch_size: int

    def to(self, device: torch.device) -> "Voxels":
        return Voxels(self.coords.to(device), self.features.to(device), self.grid, self.batch_size)


def collate_voxels(samples: Sequence[Dict[str, object]]) -> Optional[Voxels]:
    """The cached voxels of decoded samples (`tacocc.cache.dataset.decode_row`: ``voxel_coords`` (V, 3),
    ``voxel_counts`` (V,), ``voxel_features`` (V, C + 3), and ``voxel_grid``) -> `Voxels`; None when a
    sample lacks them or they lie on different grids, or on none (prep capped the points per voxel)."""
    grids = {s.get("voxel_grid") for s in samples}
    if len(grids) != 1 or None in grids or not all("voxel_coords" in s for s in samples):
        return None
    coords, features = [], []
    for b, s in enumerate(samples):
        c = np.asarray(s["voxel_coords"], dtype=np.int64)
        coords.append(np.concatenate([np.full((len(c), 1), b, np.int64), c], axis=1))
        counts = np.asarray(s["voxel_counts"], dtype=np.float32)[:, None]
        features.append(np.concatenate([np.asarray(s["voxel_features"], np.float32), counts], axis=1))
    return Voxels(
        torch.from_numpy(np.concatenate(coords)),
        torch.from_numpy(np.concatenate(features)),
        grids.pop(),  # type: ignore[arg-type]
        len(samples),
    )
