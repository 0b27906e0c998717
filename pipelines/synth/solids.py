"""The world's solids on a voxel grid: which voxel centres lie inside a box or an ellipsoid.

Both layouts' labels fill the interiors of the solids their ``fill`` mode selects with this analytic
inside test (7x faster than trimesh's ``contains`` here, with the same result).
"""

from __future__ import annotations

import numpy as np

from tacocc.geometry import invert_transform
from tacocc.grid import GridSpec

from .world import Solid


def fill_solid(s: Solid, g2l: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Linear indices of the grid voxels whose centres lie inside the solid (world frame -> lidar frame)."""
    half = s.size / 2.0 if s.kind == "box" else s.size
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    c, sn = np.cos(s.yaw), np.sin(s.yaw)
    Rw = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    world_corners = corners @ Rw.T + s.center
    lc = world_corners @ g2l[:3, :3].T + g2l[:3, 3]
    lo = np.maximum(np.floor((lc.min(0) - grid.lower) / grid.size).astype(int), 0)
    hi = np.minimum(np.ceil((lc.max(0) - grid.lower) / grid.size).astype(int), np.asarray(grid.shape))
    if np.any(hi <= lo):
        return np.zeros(0, np.int64)
    ii, jj, kk = np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij")
    idx = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], 1)
    centres = grid.index_to_world(idx)
    l2g = invert_transform(g2l)
    w = centres @ l2g[:3, :3].T + l2g[:3, 3]
    local = (w - s.center) @ Rw  # world -> solid frame
    if s.kind == "box":
        inside = np.all(np.abs(local) <= half, axis=1)
    else:
        inside = np.sum((local / half) ** 2, axis=1) <= 1.0
    return np.ravel_multi_index(idx[inside].T, grid.shape)
