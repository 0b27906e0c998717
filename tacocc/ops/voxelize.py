"""Dynamic voxelization: every point inside the grid lands in its voxel, no cap on points per voxel.

Hard voxelization (mmdet3d's, and ``tacocc_prep.lidar.voxelize`` for the cache) keeps at most ``T`` points
per voxel, so a dense voxel near the car loses points and the kept ones depend on the point order.
Dynamic voxelization (Zhou et al., "End-to-End Multi-View Fusion for 3D Object Detection in LiDAR Point
Clouds", CoRL 2019) averages all of them: the result depends only on the set of points.

Voxel features, ``F = C + 4`` columns for ``C`` point columns (``C = 5`` for the cache's x, y, z,
intensity, time_lag):

- ``[0, C)``: the mean of the voxel's point columns (x, y, z, then the rest as given);
- ``[C, C + 3)``: the offset of the mean x, y, z from the voxel centre, in metres (within +-size / 2);
- ``C + 3``: the number of points in the voxel.

Range: a point is inside when ``lower <= p < upper`` on every axis (:meth:`GridSpec.contains_points`):
a point at ``x_min`` is in voxel 0, one at ``x_max`` is outside. Points with a non-finite coordinate are
outside. Indices and range tests are done in float64 as in :class:`GridSpec`, so the voxel of a point is
``GridSpec.world_to_index`` of it.

Determinism: sums are ``index_add_`` in float64 over the unique-inverse index; on CPU ``index_add_``
adds rows in index order whatever the thread count, so the output is bitwise reproducible. (On CUDA
the scatter uses atomics: equal up to float64 rounding, then cast to the input dtype.)
"""

from __future__ import annotations

from typing import Sequence, Tuple

import torch
from torch import Tensor

from tacocc.grid import GridSpec

#: Extra voxel feature columns after the ``C`` mean point columns: offset x, y, z and the point count.
EXTRA_VOXEL_FEATURES = 4


def _check_points(points_list: Sequence[Tensor]) -> Tuple[int, torch.device, torch.dtype]:
    if isinstance(points_list, Tensor) or len(points_list) == 0:
        raise ValueError("points_list must be a non-empty sequence of (N_i, C) tensors, one per sample")
    first = points_list[0]
    for i, p in enumerate(points_list):
        if not isinstance(p, Tensor) or p.dim() != 2 or p.shape[1] < 3:
            shape = tuple(p.shape) if isinstance(p, Tensor) else type(p).__name__
            raise ValueError(f"points_list[{i}] must be an (N, C >= 3) tensor, got {shape}")
        if not p.dtype.is_floating_point:
            raise ValueError(f"points_list[{i}] must be floating point, got {p.dtype}")
        if p.shape[1] != first.shape[1] or p.dtype != first.dtype or p.device != first.device:
            raise ValueError(
                f"points_list[{i}] is {tuple(p.shape)} {p.dtype} on {p.device}; "
                f"points_list[0] is (N, {first.shape[1]}) {first.dtype} on {first.device}"
            )
    return int(first.shape[1]), first.device, first.dtype


def dynamic_voxelize(points_list: Sequence[Tensor], grid: GridSpec) -> Tuple[Tensor, Tensor, Tensor]:
    """Voxelizes a batch of point clouds on ``grid``.

    Args:
        points_list: ``B`` tensors (N_i, C), C >= 3, columns x, y, z first, in the grid's frame; one
            floating dtype and device for all. A sample may have no points.
        grid: the voxel grid (range and voxel size).

    Returns:
        coords: (V, 4) int64 ``(batch, x, y, z)`` of the non-empty voxels, unique, sorted by
            (batch, x, y, z).
        features: (V, C + 4) in the points' dtype: mean point columns, mean xyz minus voxel centre, count
            (see the module doc).
        point_to_voxel: (sum N_i,) int64 row in ``coords`` of each point in input order (samples
            concatenated), ``-1`` for points outside the grid.
    """
    C, device, dtype = _check_points(points_list)
    sizes = torch.tensor([int(p.shape[0]) for p in points_list], device=device)
    points = torch.cat(list(points_list), dim=0)
    batch = torch.repeat_interleave(torch.arange(len(points_list), device=device), sizes)
    lower = torch.tensor(grid.lower, dtype=torch.float64, device=device)
    upper = torch.tensor(grid.upper, dtype=torch.float64, device=device)
    size = torch.tensor(grid.size, dtype=torch.float64, device=device)
    shape = torch.tensor(grid.shape, device=device)
    X, Y, Z = grid.shape

    xyz = points[:, :3].double()
    inside = ((xyz >= lower) & (xyz < upper)).all(dim=1)  # NaN compares false: outside
    rows = torch.nonzero(inside).squeeze(1)
    # clamped: a point a hair below the upper bound can round up to index == shape
    index = torch.floor((xyz[rows] - lower) / size).long()
    index = torch.minimum(index.clamp_(min=0), shape - 1)
    b = batch[rows]
    keys = ((b * X + index[:, 0]) * Y + index[:, 1]) * Z + index[:, 2]
    uniq, inverse, counts = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)

    coords = torch.stack([uniq // (X * Y * Z), (uniq // (Y * Z)) % X, (uniq // Z) % Y, uniq % Z], dim=1)
    sums = torch.zeros(uniq.shape[0], C, dtype=torch.float64, device=device)
    sums.index_add_(0, inverse, points[rows].double())
    count = counts.double()[:, None]
    mean = sums / count
    centre = lower + (coords[:, 1:].double() + 0.5) * size
    features = torch.cat([mean, mean[:, :3] - centre, count], dim=1).to(dtype)

    point_to_voxel = torch.full((points.shape[0],), -1, dtype=torch.long, device=device)
    point_to_voxel[rows] = inverse
    return coords, features, point_to_voxel
