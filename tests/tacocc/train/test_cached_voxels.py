"""Training on the cache's voxels is training on the dynamic voxels of its points, to the last bit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from micro_config import FAST, micro

from tacocc.cache.dataset import CacheDataset
from tacocc.model.batch import collate
from tacocc.ops.voxelize import dynamic_voxelize
from tacocc.presets import PRESETS
from tacocc.train.columns import training_columns
from tacocc.train.loop import train


def test_prep_cached_the_dynamic_voxels_of_the_points_it_cached(synth_cache):
    ds = CacheDataset(synth_cache)
    grid = PRESETS["tiny"].lidar_grid
    assert ds.voxel_grid == grid
    for i in range(len(ds)):
        batch = collate([ds[i]])
        coords, feats, _ = dynamic_voxelize(batch.points, grid)
        assert len(coords) > 1000
        assert torch.equal(batch.voxels.coords, coords) and torch.equal(batch.voxels.features, feats)


def test_the_training_loader_reads_voxels_and_no_points(synth_cache):
    sample = CacheDataset(synth_cache, split="train", columns=training_columns(micro()))[0]
    assert "voxel_coords" in sample and "labels" in sample and "images" in sample
    assert "points" not in sample and "sky_masks" not in sample
    assert collate([sample]).points is None


def test_a_few_steps_on_cached_voxels_give_the_losses_of_dynamic_voxels(synth_cache, tmp_path):
    cfg = replace(FAST, steps=3, checkpoint_every=3, split="val", tensorboard="off")
    voxels = train(micro(), cfg, synth_cache, tmp_path / "voxels", show_progress=False)
    points = train(micro(), replace(cfg, cached_voxels=False), synth_cache, tmp_path / "points", show_progress=False)
    a, b = (np.array([[r["loss"], r["ce"], r["lovasz"]] for r in rows]) for rows in (voxels, points))
    assert a.shape == (3, 3) and len(set(a[:, 0])) == 3  # three different steps
    np.testing.assert_array_equal(a, b)  # every bit
