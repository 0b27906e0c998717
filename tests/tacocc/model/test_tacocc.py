"""The assembled model: presets, a tiny forward + backward on a synthetic cache batch, parameter counts."""

from __future__ import annotations

import pytest
import torch

from tacocc.cache.dataset import CacheDataset
from tacocc.model.batch import collate
from tacocc.model.config import ABLATIONS, config_by_name, paper, tiny
from tacocc.model.objective import training_loss
from tacocc.model.tacocc import TACOcc, count_parameters


def test_tiny_forward_backward_on_a_synthetic_cache_batch(synth_cache):
    torch.manual_seed(0)
    cfg = tiny()
    model = TACOcc(cfg).train()
    batch = collate([CacheDataset(synth_cache, split="train")[0]])
    out = model(batch)
    # training: coarse logits on the volume, fine logits at the (bounded) refined voxels, no dense grid
    assert out.logits is None and out.head.coarse_logits.shape == (1, 17, 100, 100, 8)
    assert 0 < out.head.fine_index.shape[0] <= cfg.head.max_refine * 8 and out.head.fine_logits.shape[1] == 17
    ks = out.chosen_k(0)
    assert ks.numel() == out.fused.image_queries.shape[0] + out.fused.lidar_queries.shape[0] > 1000
    assert set(ks.unique().tolist()) <= {1, 2, 3, 4}
    terms = training_loss(out, batch, cfg.loss)
    assert torch.isfinite(terms["total"]) and set(terms) >= {"ce", "lovasz", "coarse_ce", "coarse_lovasz", "occ", "total"}
    terms["total"].backward()
    for name in ("image.backbone.conv1.weight", "lidar.input_block.0.conv1.weight", "fuser.k_image.mlp.0.weight", "head.fine.0.weight"):
        param = dict(model.named_parameters()).get(name)
        if param is None:  # names of the branches' first layers are theirs; find a weight under the prefix
            param = next(p for n, p in model.named_parameters() if n.startswith(name.split(".")[0] + ".") and p.ndim > 1)
        assert param.grad is not None and param.grad.abs().sum() > 0, name


def test_eval_predictions_are_deterministic(synth_cache):
    torch.manual_seed(0)
    model = TACOcc(tiny()).eval()
    batch = collate([CacheDataset(synth_cache, split="val")[0]])
    with torch.no_grad():
        a, b = model(batch).predictions(), model(batch).predictions()
    assert a.dtype == torch.uint8 and a.shape == (1, 200, 200, 16) and torch.equal(a, b)


def test_paper_preset_builds_with_the_published_shapes():
    cfg = paper()
    assert cfg.image.image_size == (896, 1600) and cfg.image.backbone_depth == 101
    assert cfg.volume_shape == (128, 128, 16) and cfg.fuser.k_candidates == (1, 2, 3, 4) and cfg.head.cascade_ratio == 2
    n = count_parameters(TACOcc(cfg))
    assert n == PAPER_PARAMETERS  # the figure quoted in the README


PAPER_PARAMETERS = 51_108_223  # 44,558 of them in the training-only rendering network


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_every_ablation_builds(name):
    cfg = config_by_name(f"tiny/{name}")
    assert cfg.name == f"tiny-{name}"
    TACOcc(cfg)


def test_unknown_names_are_clear_errors():
    with pytest.raises(ValueError, match="presets are tiny, paper"):
        config_by_name("huge")
    with pytest.raises(ValueError, match="unknown ablation 'k9'"):
        config_by_name("tiny/k9")
