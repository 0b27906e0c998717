"""`collate_voxels`: the cached voxels of samples -> one batch of (batch, x, y, z) rows and 9 features."""

from __future__ import annotations

import numpy as np
import torch

from tacocc.grid import GridSpec
from tacocc.model.voxels import collate_voxels

GRID = GridSpec((0.0, 0.0, 0.0, 4.0, 4.0, 2.0), (1.0, 1.0, 1.0))


def _sample(coords, counts, grid=GRID):
    n = len(coords)
    feats = np.arange(n * 8, dtype=np.float32).reshape(n, 8)
    return {
        "voxel_coords": np.asarray(coords, np.uint16).reshape(n, 3),
        "voxel_counts": np.asarray(counts, np.int32),
        "voxel_features": feats,
        "voxel_grid": grid,
    }


def test_samples_stack_with_their_batch_index_and_the_count_as_last_feature():
    v = collate_voxels([_sample([[0, 1, 1], [3, 3, 1]], [2, 7]), _sample([], []), _sample([[2, 0, 0]], [1])])
    assert v.batch_size == 3 and v.grid == GRID
    assert v.coords.dtype == torch.int64
    np.testing.assert_array_equal(v.coords.numpy(), [[0, 0, 1, 1], [0, 3, 3, 1], [2, 2, 0, 0]])
    assert v.features.shape == (3, 9) and v.features.dtype == torch.float32
    np.testing.assert_array_equal(v.features[:, 8].numpy(), [2, 7, 1])
    np.testing.assert_array_equal(v.features[2, :8].numpy(), np.arange(8))


def test_no_voxels_when_a_sample_lacks_them_or_the_grids_differ():
    assert collate_voxels([_sample([[0, 0, 0]], [1]), {"points": np.zeros((1, 5))}]) is None
    other = GridSpec(GRID.pc_range, (2.0, 2.0, 2.0))
    assert collate_voxels([_sample([[0, 0, 0]], [1]), _sample([[0, 0, 0]], [1], other)]) is None
    assert collate_voxels([_sample([[0, 0, 0]], [1], None)]) is None  # prep capped the points per voxel
