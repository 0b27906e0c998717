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
    assert torch.isfinite(terms["total"]) and set(terms) >= {
        "ce",
        "lovasz",
        "coarse_ce",
        "coarse_lovasz",
        "occ",
        "total",
    }
    terms["total"].backward()
    params = dict(model.named_parameters())
    # the first layer of each branch, the fuser's k and weight networks, the head's first and last stages:
    # the loss reaches the start of every path
    for name in (
        "image.backbone.conv1.weight",
        "lidar.stem.conv.weight",
        "fuser.k_image.mlp.0.weight",
        "fuser.weight_image.weight",
        "fuser.weight_lidar.weight",
        "head.stem.0.weight",
        "head.fine.0.weight",
    ):
        assert name in params, f"{name} is not a parameter of the model"
        assert params[name].grad is not None and params[name].grad.abs().sum() > 0, name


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


# paper Tab. 3 and 4, row by row: (fuser mode, k candidates or fixed k, L_rgb, L_pc)
ABLATION_ROWS = {
    "base": ("none", None, None, None),
    "fix_k": ("fixed", 4, None, None),
    "dynamic_k": ("dynamic", (1, 2, 3, 4), None, None),
    "k1": ("fixed", 1, None, None),
    "k2": ("fixed", 2, None, None),
    "k3": ("fixed", 3, None, None),
    "k1-2": ("dynamic", (1, 2), None, None),
    "k1-3": ("dynamic", (1, 2, 3), None, None),
    "k1-4": ("dynamic", (1, 2, 3, 4), None, None),
    "l_rgb": ("dynamic", (1, 2, 3, 4), True, False),
    "l_pc": ("dynamic", (1, 2, 3, 4), True, True),
}


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_every_ablation_builds_the_row_it_names(name):
    assert set(ABLATION_ROWS) == set(ABLATIONS)
    cfg = config_by_name(f"tiny/{name}")
    mode, k, rgb, pc = ABLATION_ROWS[name]
    assert cfg.name == f"tiny-{name}" and cfg.fuser.mode == mode
    if mode == "fixed":
        assert cfg.fuser.fixed_k == k
    elif mode == "dynamic":
        assert cfg.fuser.k_candidates == k
    assert (cfg.rendering is None) == (rgb is None)
    if rgb is not None:
        assert (cfg.rendering.rgb, cfg.rendering.pc) == (rgb, pc)
    model = TACOcc(cfg)
    assert (model.rendering is None) == (rgb is None)
    # the head takes what the fuser gives: Concat(F_I, F_L) without fusion, 4 C with it
    assert cfg.head.in_channels == (2 if mode == "none" else 4) * cfg.fuser.channels


def test_unknown_names_are_clear_errors():
    with pytest.raises(ValueError, match="presets are tiny, paper"):
        config_by_name("huge")
    with pytest.raises(ValueError, match="unknown ablation 'k9'"):
        config_by_name("tiny/k9")
