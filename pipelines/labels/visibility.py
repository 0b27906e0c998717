"""Visibility masks of one keyframe's labels, by ray casting through the grid as Occ3D describes them.

- ``mask_lidar``: the voxels a lidar ray passes through or ends in, for the rays of the keyframe and of
  the sweeps since the previous keyframe (the files a 10-sweep input aggregates), each traced from its
  own sensor position to each of its returns (`raycast.segment_cells`; the synthetic world's Occ3D
  masks trace the same cells with `pipelines.synth.kitti_visibility`);
- ``mask_camera``: for each camera, a ray through every ``step``-th pixel (at 1600 px width; scaled to
  the image's) walks the grid from the camera centre and marks every voxel up to and including the first
  occupied voxel of the labels; a ray that meets none marks the voxels up to where it leaves the grid
  (`raycast.first_hit_cells`).

Both masks are written beside the label as ``<lidar file>.visibility.npz`` (``mask_lidar``,
``mask_camera``: uint8 0/1 on the label grid), byte-reproducibly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence, Tuple

import numpy as np

from tacocc.geometry import invert_transform
from tacocc.grid import GridSpec
from tacocc.io import atomic_path
from tacocc.occ3d import deterministic_npz

from .raycast import first_hit_cells, segment_cells

NUSCENES_WIDTH = 1600


def lidar_visible(rays: Sequence[Tuple[np.ndarray, np.ndarray]], grid: GridSpec) -> np.ndarray:
    """(X, Y, Z) bool from ``rays``: (origin (3,), returns (N, 3)) per lidar file, in the grid's frame."""
    seen = np.zeros(grid.shape, bool)
    for origin, ends in rays:
        if len(ends):
            seen |= segment_cells(origin, ends, grid)
    return seen


def pixel_directions(intrinsic: np.ndarray, width: int, height: int, step: float) -> np.ndarray:
    """(R, 3) unit directions in the camera frame through pixels every ``step`` pixels (at 1600 px
    width: the spacing scales with the image), offset half a step into the image."""
    s = max(step * width / NUSCENES_WIDTH, 1.0)
    u, v = np.meshgrid(np.arange(s / 2, width, s), np.arange(s / 2, height, s))
    uv1 = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    d = uv1 @ np.linalg.inv(intrinsic).T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def cameras_visible(cameras: Sequence[Tuple[np.ndarray, np.ndarray, int, int]], lidar_to_global: np.ndarray,
                    occupied: np.ndarray, grid: GridSpec, step: float) -> np.ndarray:
    """The camera mask over ``cameras``: (camera -> global (4, 4), intrinsic (3, 3), width, height) each."""
    g2l = invert_transform(lidar_to_global)
    seen = np.zeros(grid.shape, bool)
    for cam_to_global, intrinsic, width, height in cameras:
        T = g2l @ cam_to_global
        dirs = pixel_directions(intrinsic, width, height, step) @ T[:3, :3].T
        seen |= first_hit_cells(T[:3, 3], dirs, occupied, grid)
    return seen


def write_visibility(path: Path, mask_lidar: np.ndarray, mask_camera: np.ndarray) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(deterministic_npz({"mask_lidar": np.asarray(mask_lidar, np.uint8),
                                           "mask_camera": np.asarray(mask_camera, np.uint8)}))
    return Path(path)


def read_visibility(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """(mask_lidar, mask_camera) as bool arrays from a ``.visibility.npz``."""
    with np.load(path, allow_pickle=False) as npz:
        return npz["mask_lidar"].astype(bool), npz["mask_camera"].astype(bool)
