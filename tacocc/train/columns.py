"""The cache columns each stage reads: nothing is read or decoded that the stage does not use.

| stage                             | reads                                                                 |
|-----------------------------------|-----------------------------------------------------------------------|
| training                          | images, camera matrices, labels (+ Occ3D masks with a masked loss), voxels |
| training, rendering module        | + sky masks, points (the Gaussians' anchors)                          |
| training, depth supervision       | + points                                                              |
| training, ``cached_voxels=false`` | points instead of voxels (the lidar branch voxelizes them)            |
| prediction                        | images, camera matrices, voxels (points when the voxels are on another grid) |
| evaluation                        | labels (+ the Occ3D mask scored): `tacocc_eval.labels.CacheLabels`    |

The class weights read ``label_counts`` once, on their own (`tacocc.train.loop.split_class_counts`).
"""

from __future__ import annotations

from typing import Optional, Tuple

from ..cache.dataset import cached_voxel_grid
from ..model.config import TACOccConfig

BOOKKEEPING = ("sample_token", "scene_name", "split", "labelset", "target_scene")
CAMERAS = ("camera_names", "images", "lidar_to_image")
VOXELS = ("voxel_coords", "voxel_counts", "voxel_features", "num_voxels")
POINTS = ("points", "num_points")
LABELS = ("has_labels", "labels", "num_labels", "label_shape")


def training_columns(cfg: TACOccConfig, cached_voxels: bool = True) -> Tuple[str, ...]:
    """The columns a training step of ``cfg`` uses; ``cached_voxels=False`` reads the points instead of
    the voxels (the lidar branch voxelizes them: the same input, bit for bit)."""
    rendering = cfg.rendering is not None and cfg.rendering.enabled
    columns = BOOKKEEPING + CAMERAS + LABELS
    if cfg.loss.visibility_mask != "none":
        columns += (f"mask_{cfg.loss.visibility_mask}",)
    if cached_voxels:
        columns += VOXELS
    if not cached_voxels or rendering or cfg.loss.depth_weight > 0:
        columns += POINTS
    if rendering:
        columns += ("sky_masks",)
    return columns


def prediction_columns(cfg: TACOccConfig, manifest: Optional[dict] = None) -> Tuple[str, ...]:
    """The columns a forward pass of ``cfg`` uses on a cache with this ``manifest``: the voxels when they lie
    on the lidar branch's input grid, else the points."""
    grid = None if manifest is None else cached_voxel_grid(manifest)
    lidar = VOXELS if grid is not None and grid == cfg.lidar.input_grid else POINTS
    return BOOKKEEPING + CAMERAS + lidar
