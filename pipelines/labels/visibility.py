"""Visibility masks of one keyframe's labels, by ray casting through the grid as Occ3D describes them.

- ``mask_lidar``: the voxels a lidar ray passes through or ends in, for the rays of the keyframe and of
  the sweeps since the previous keyframe (the files a 10-sweep input aggregates), each traced from its
  own sensor position to each of its returns (`raycast.segment_cells`; the synthetic world's Occ3D
  masks trace the same cells with `tacocc_prep.synth.visibility`);
- ``mask_camera``: Occ3D's rule: for each camera, a ray from its centre to the centre of every occupied
  voxel of the labels that projects into its image marks the voxels it crosses up to and including the
  first occupied one (`raycast.first_hit_cells`); voxels no such ray reaches are not observed, so free
  space towards the sky is not (no ray ends there).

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

MIN_DEPTH = 0.1  # metres in front of a camera for a voxel centre to project


def lidar_visible(rays: Sequence[Tuple[np.ndarray, np.ndarray]], grid: GridSpec) -> np.ndarray:
    """(X, Y, Z) bool from ``rays``: (origin (3,), returns (N, 3)) per lidar file, in the grid's frame."""
    seen = np.zeros(grid.shape, bool)
    for origin, ends in rays:
        if len(ends):
            seen |= segment_cells(origin, ends, grid)
    return seen


def cameras_visible(
    cameras: Sequence[Tuple[np.ndarray, np.ndarray, int, int]],
    lidar_to_global: np.ndarray,
    occupied: np.ndarray,
    grid: GridSpec,
) -> np.ndarray:
    """The camera mask (see the module docstring) over ``cameras``: (camera -> global (4, 4), intrinsic
    (3, 3) for an image of width x height, width, height) each; ``occupied`` (X, Y, Z) bool."""
    g2l = invert_transform(lidar_to_global)
    targets = grid.index_to_world(np.argwhere(occupied))
    seen = np.zeros(grid.shape, bool)
    for cam_to_global, intrinsic, width, height in cameras:
        T = g2l @ cam_to_global  # camera -> grid frame
        Ti = invert_transform(T)
        p = targets @ Ti[:3, :3].T + Ti[:3, 3]
        z = p[:, 2]
        front = z > MIN_DEPTH
        u = intrinsic[0, 0] * p[front, 0] / z[front] + intrinsic[0, 2]
        v = intrinsic[1, 1] * p[front, 1] / z[front] + intrinsic[1, 2]
        shown = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        rays = targets[front][shown] - T[:3, 3]
        if len(rays):
            seen |= first_hit_cells(T[:3, 3], rays / np.linalg.norm(rays, axis=1, keepdims=True), occupied, grid)
    return seen


def write_visibility(path: Path, mask_lidar: np.ndarray, mask_camera: np.ndarray) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(
            deterministic_npz(
                {"mask_lidar": np.asarray(mask_lidar, np.uint8), "mask_camera": np.asarray(mask_camera, np.uint8)}
            )
        )
    return Path(path)


def read_visibility(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """(mask_lidar, mask_camera) as bool arrays from a ``.visibility.npz``."""
    with np.load(path, allow_pickle=False) as npz:
        return npz["mask_lidar"].astype(bool), npz["mask_camera"].astype(bool)
