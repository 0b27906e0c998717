"""GPU readiness checked on a CPU: a training step under bf16 autocast (the dtype rules of the CUDA bf16
path), a float64 run that stays float64, and no tensor created without naming its device.

The model is the ``tiny`` preset with the rendering module (``tiny/l_pc``, so that every custom autograd
function runs: LSS pooling, sparse conv, the rasterizer's compositing), shrunk so that a bf16 step takes
seconds on a CPU without bf16 convolution kernels: 64 x 112 images, a 25 x 25 x 4 volume, 16 channels.
"""

from __future__ import annotations

import traceback
from dataclasses import replace
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode

import tacocc
from tacocc.cache.dataset import CacheDataset
from tacocc.model.batch import collate
from tacocc.model.config import ABLATIONS, tiny
from tacocc.model.fuser import FuserConfig
from tacocc.model.objective import training_loss
from tacocc.model.tacocc import TACOcc

HW = (64, 112)


def small_tiny():
    t = ABLATIONS["l_pc"](tiny())
    c = 16
    fuser = FuserConfig(channels=c, mode="dynamic", k_candidates=(1, 2, 3, 4))
    return replace(
        t,
        name="small-tiny-l_pc",
        image=replace(
            t.image,
            image_size=HW,
            voxel_size=(4.0, 4.0, 2.0),
            context_channels=c,
            neck_channels=16,
            depth_net_channels=16,
            depth_step=2.0,
        ),
        lidar=replace(t.lidar, out_shape=(25, 25, 4), channels=(8, 16, 16), out_channels=c),
        fuser=fuser,
        head=replace(t.head, in_channels=fuser.out_channels, channels=16, fine_hidden=16, max_refine=256),
        rendering=replace(t.rendering, max_anchors=256, iterations=2, downscale=2),
    )


def small_batch(cache: Path, index: int = 0):
    """A cache sample with its images and cameras brought to ``HW``."""
    batch = collate([CacheDataset(cache, split="train")[index]])
    B, N, _, H, W = batch.images.shape
    images = F.interpolate(batch.images.reshape(B * N, 3, H, W), size=HW, mode="area").reshape(B, N, 3, *HW)
    scale = torch.tensor([HW[1] / W, HW[0] / H, 1.0, 1.0])[:, None]
    sky = F.interpolate(batch.sky_masks.reshape(B * N, 1, H, W).float(), size=HW, mode="nearest") > 0
    return replace(batch, images=images, lidar_to_image=batch.lidar_to_image * scale, sky_masks=sky.reshape(B, N, *HW))


def _trainable(model):
    return [(n, p) for n, p in model.named_parameters() if p.requires_grad]


def test_a_training_step_under_cpu_bf16_autocast(synth_cache):
    torch.manual_seed(0)
    cfg = small_tiny()
    model = TACOcc(cfg).train()
    batch = small_batch(synth_cache)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch)
        terms = training_loss(out, batch, cfg.loss)
    assert out.head.coarse_logits.dtype == torch.bfloat16  # autocast was on: convolutions ran in bf16
    assert set(terms) >= {"ce", "lovasz", "coarse_ce", "coarse_lovasz", "pc", "rgb", "total"}
    for name, value in terms.items():
        assert value.dtype == torch.float32 and torch.isfinite(value), (name, value)
    terms["total"].backward()
    for name, p in _trainable(model):
        assert p.grad is not None and p.grad.dtype == p.dtype and bool(torch.isfinite(p.grad).all()), name
    torch.optim.AdamW(model.parameters(), lr=1e-3).step()
    assert all(bool(torch.isfinite(p).all()) for p in model.parameters())
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):  # inference in bf16 too
        pred = model.eval()(batch).predictions()
    assert pred.shape == (1, 200, 200, 16) and pred.dtype == torch.uint8


def test_float64_in_float64_out(synth_cache):
    torch.manual_seed(0)
    cfg = small_tiny()
    model = TACOcc(cfg).double().train()
    b = small_batch(synth_cache)
    batch = replace(
        b, images=b.images.double(), lidar_to_image=b.lidar_to_image.double(), points=[p.double() for p in b.points]
    )
    out = model(batch)
    terms = training_loss(out, batch, cfg.loss)
    assert out.head.fine_logits.dtype == torch.float64 and out.image.features.dtype == torch.float64
    assert out.lidar.features.dtype == torch.float64 and out.fused.features.dtype == torch.float64
    assert all(v.dtype == torch.float64 for v in terms.values()), {k: v.dtype for k, v in terms.items()}
    terms["total"].backward()
    assert all(p.grad.dtype == torch.float64 for _, p in _trainable(model))
    with torch.no_grad():
        assert model.eval()(batch).logits.dtype == torch.float64


FACTORIES = {
    torch.zeros,
    torch.ones,
    torch.empty,
    torch.full,
    torch.arange,
    torch.tensor,
    torch.as_tensor,
    torch.rand,
    torch.randn,
    torch.randint,
    torch.randperm,
    torch.linspace,
    torch.eye,
}
PACKAGE = str(Path(tacocc.__file__).parent)


class DevicelessFactoryCalls(TorchFunctionMode):
    """Records the lines of the ``tacocc`` package that create a tensor without naming its device: on a
    GPU such a tensor lands on the CPU (and either fails against the CUDA tensors or costs a copy)."""

    def __init__(self) -> None:
        super().__init__()
        self.sites = set()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        from_tensor = func is torch.as_tensor and args and isinstance(args[0], torch.Tensor)
        if func in FACTORIES and kwargs.get("device") is None and not from_tensor:
            ours = [f for f in traceback.extract_stack()[:-1] if f.filename.startswith(PACKAGE)]
            if ours:
                self.sites.add(f"{Path(ours[-1].filename).relative_to(PACKAGE)}:{ours[-1].lineno}: {ours[-1].line}")
        return func(*args, **kwargs)


def _step_and_predict(model, batch, cfg):
    model.train()
    training_loss(model(batch), batch, cfg.loss)["total"].backward()
    model.eval()
    with torch.no_grad():
        model(batch)


def test_every_tensor_the_model_creates_names_its_device(synth_cache):
    torch.manual_seed(0)
    cfg = small_tiny()
    model = TACOcc(cfg)
    batch = small_batch(synth_cache)
    with DevicelessFactoryCalls() as calls:
        _step_and_predict(model, batch, cfg)
    assert not calls.sites, "\n".join(sorted(calls.sites))


def test_the_device_check_catches_a_forgotten_device(synth_cache, monkeypatch):
    """The check above can fail: a ``torch.zeros`` without ``device=`` planted in the fuser's scatter."""
    import tacocc.model.fuser as fuser

    torch.manual_seed(0)
    cfg = small_tiny()
    model = TACOcc(cfg)
    batch = small_batch(synth_cache)
    real = fuser._scatter

    def careless(coords, feats, shape):
        return real(coords, feats, shape) + torch.zeros(shape[1], 1, 1, 1)  # no device: a CPU tensor on a GPU

    monkeypatch.setattr(fuser, "_scatter", careless)
    with DevicelessFactoryCalls() as calls:
        _step_and_predict(model, batch, cfg)
    # reported at the package's innermost frames above the planted call: the fuser's two _scatter calls
    assert calls.sites and all(site.startswith("model/fuser.py:") and "_scatter(" in site for site in calls.sites)


@pytest.mark.parametrize("name", ["none", "fixed"])
def test_the_fusion_modes_also_run_under_bf16(synth_cache, name):
    torch.manual_seed(0)
    cfg = small_tiny()
    fuser = replace(cfg.fuser, mode=name)
    cfg = replace(cfg, fuser=fuser, head=replace(cfg.head, in_channels=fuser.out_channels), rendering=None)
    model = TACOcc(cfg).train()
    batch = small_batch(synth_cache)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        terms = training_loss(model(batch), batch, cfg.loss)
    terms["total"].backward()
    assert torch.isfinite(terms["total"]) and all(p.grad is not None for _, p in _trainable(model))
