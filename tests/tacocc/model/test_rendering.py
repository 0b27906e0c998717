"""The rendering module: anchors, the parameter network, the inner loop, L_pc's gradient path, and that
inference does not see it."""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from tacocc.grid import GridSpec
from tacocc.model.batch import Batch
from tacocc.model.config import LossConfig, TACOccConfig
from tacocc.model.fuser import FuserConfig
from tacocc.model.head import HeadConfig
from tacocc.model.image_branch import tiny_image_branch
from tacocc.model.lidar_branch import LidarBranchConfig
from tacocc.model.rendering import (
    NUM_PARAMS,
    RenderingConfig,
    RenderingModule,
    consistency_loss,
    conv3d_at,
    paper_rendering,
    refine_parameters,
    render_views,
    save_render_grid,
    select_anchors,
    tiny_rendering,
    voxel_filter,
)
from tacocc.model.tacocc import TACOcc

RANGE = (-16.0, -16.0, -4.0, 16.0, 16.0, 4.0)
GRID = GridSpec(RANGE, (2.0, 2.0, 2.0))  # 16 x 16 x 4


def _ring(num: int, H: int, W: int) -> torch.Tensor:
    """(num, 4, 4) lidar -> image for cameras 1.6 m up, looking out horizontally at yaws 0, 60, 120, ..."""
    axes = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    mats = []
    for n in range(num):
        a = np.deg2rad(60.0 * n)
        rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = axes @ rz.T
        T[:3, 3] = -T[:3, :3] @ np.array([0.0, 0.0, 1.6])
        V = np.eye(4)
        V[:3, :3] = [[0.6 * W, 0.0, W / 2], [0.0, 0.6 * W, H / 2], [0.0, 0.0, 1.0]]
        mats.append(V @ T)
    return torch.tensor(np.stack(mats), dtype=torch.float32)


def _frame(seed=0, N=6, H=32, W=48, n=400):
    """A synthetic frame: the six views of known Gaussians (ground and walls around the ego), sky above the
    horizon, and the Gaussians' centres as the lidar points."""
    g = torch.Generator().manual_seed(seed)
    r = 4 + 10 * torch.rand(n, generator=g)
    a = 2 * math.pi * torch.rand(n, generator=g)
    z = torch.where(torch.rand(n, generator=g) < 0.5, torch.full((n,), -1.5), -1.5 + 3 * torch.rand(n, generator=g))
    means = torch.stack([r * torch.cos(a), r * torch.sin(a), z], 1)
    theta = torch.zeros(n, NUM_PARAMS)
    theta[:, :3] = means
    theta[:, 3:6] = math.log(0.6)
    theta[:, 6] = 1.0
    theta[:, 10] = 2.0
    theta[:, 11:] = 3 * torch.randn(n, 3, generator=g)
    cams = _ring(N, H, W)
    with torch.no_grad():
        images = render_views(theta, cams, (H, W))[0].clamp(0, 1)
    sky = torch.zeros(N, H, W, dtype=torch.bool)
    sky[:, : H // 4] = True
    points = torch.cat([means, torch.zeros(n, 2)], 1)
    return Batch(images[None], cams[None], [points], sky_masks=sky[None])


def _fused(batch, C=8, seed=1, requires_grad=False):
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(1, *GRID.shape, generator=g) < 0.3
    feats = torch.randn(1, C, *GRID.shape, generator=g) * occ[:, None]
    feats.requires_grad_(requires_grad)
    return SimpleNamespace(features=feats), SimpleNamespace(grid=GRID)


def test_config_switches_and_presets():
    with pytest.raises(ValueError, match="pc needs rgb"):
        RenderingConfig(rgb=False, pc=True)
    assert not RenderingConfig(rgb=False, pc=False).enabled
    with pytest.raises(ValueError, match="rgb off"):
        RenderingModule(RenderingConfig(rgb=False, pc=False), 8)
    with pytest.raises(ValueError, match="pc_reduction"):
        RenderingConfig(pc_reduction="max")
    t, p = tiny_rendering(), paper_rendering()
    assert (t.downscale, t.iterations, t.lambda_dssim) == (2, 3, 0.2) and p.max_anchors > t.max_anchors
    lr = RenderingConfig(lr_means=1.0, lr_shape=2.0, lr_opacity=3.0, lr_color=4.0).learning_rates()
    assert lr.tolist() == [1.0] * 3 + [2.0] * 7 + [3.0] + [4.0] * 3


def test_voxel_filter_keeps_one_centroid_per_cell():
    pts = torch.tensor([[0.1, 0.1, 0.1], [0.3, 0.1, 0.1], [1.2, 0.0, 0.0], [-0.2, 0.0, 0.0]])
    out = voxel_filter(pts, 0.5)
    assert out.shape == (3, 3)
    assert torch.allclose(out, torch.tensor([[-0.2, 0.0, 0.0], [0.2, 0.1, 0.1], [1.2, 0.0, 0.0]]))


def test_anchors_are_lidar_points_then_the_other_occupied_voxel_centres():
    occupied = torch.zeros(1, *GRID.shape, dtype=torch.bool)
    occupied[0, 8, 8, 2] = occupied[0, 0, 0, 0] = occupied[0, 3, 4, 1] = True
    # two points in voxel (8, 8, 2), one outside the grid
    pts = torch.tensor([[0.5, 0.5, 0.5, 0, 0], [0.6, 0.5, 0.5, 0, 0], [40.0, 0, 0, 0, 0]])
    a = select_anchors([pts], occupied, GRID, point_filter=0.5, max_anchors=10)
    assert a.from_points.tolist() == [True, False, False]
    assert torch.allclose(a.positions[0], torch.tensor([0.55, 0.5, 0.5]))
    assert a.voxels.tolist() == [[0, 8, 8, 2], [0, 0, 0, 0], [0, 3, 4, 1]]  # (8, 8, 2) is not repeated as a centre
    assert torch.allclose(a.positions[1:], torch.tensor([[-15.0, -15.0, -3.0], [-9.0, -7.0, -1.0]]))
    capped = select_anchors(
        [pts], occupied, GRID, point_filter=0.5, max_anchors=2, generator=torch.Generator().manual_seed(0)
    )
    assert capped.from_points.tolist() == [True, False] and capped.voxels.shape == (2, 4)


def test_conv_at_anchors_equals_the_dense_conv_there():
    torch.manual_seed(0)
    conv = nn.Conv3d(5, 7, 3, padding=1).double()
    vol = torch.randn(2, 5, 6, 5, 4, dtype=torch.float64)
    voxels = torch.tensor([[0, 0, 0, 0], [1, 5, 4, 3], [0, 2, 3, 1], [1, 0, 4, 2]])
    dense = conv(vol)
    ref = dense[voxels[:, 0], :, voxels[:, 1], voxels[:, 2], voxels[:, 3]]
    assert torch.allclose(conv3d_at(vol, voxels, conv.weight, conv.bias), ref, atol=1e-12)


def test_refine_parameters_is_adam_with_a_step_per_column():
    g = torch.Generator().manual_seed(0)
    target, theta0 = torch.randn(5, 4, generator=g), torch.randn(5, 4, generator=g)

    def loss_fn(t):
        return ((t - target) ** 2 * torch.arange(1.0, 5.0)).sum()

    final, losses = refine_parameters(theta0, loss_fn, 7, torch.full((4,), 0.05), eps=1e-8)
    ref = theta0.clone().requires_grad_(True)
    opt = torch.optim.Adam([ref], lr=0.05, eps=1e-8)
    for _ in range(7):
        opt.zero_grad()
        loss_fn(ref).backward()
        opt.step()
    assert torch.allclose(final, ref.detach(), atol=1e-6) and len(losses) == 7 and losses[-1] < losses[0]
    frozen, _ = refine_parameters(theta0, loss_fn, 3, torch.tensor([0.05, 0.0, 0.05, 0.0]))
    assert torch.equal(frozen[:, 1], theta0[:, 1]) and not torch.equal(frozen[:, 0], theta0[:, 0])


def test_the_inner_loop_lowers_l_rgb_on_a_synthetic_frame():
    torch.manual_seed(0)
    batch = _frame(n=250)
    fused, lidar = _fused(batch)
    cfg = RenderingConfig(iterations=6, downscale=1, max_anchors=400, tile_size=8, init_scale=0.25)
    res = RenderingModule(cfg, 8).run(fused, batch, lidar, keep_images=True)
    assert (
        200 < res.anchors.from_points.sum() <= 250 and res.anchors.voxels.shape[0] == 400
    )  # points first, then centres
    assert len(res.inner_losses) == 6
    assert res.rgb_final < 0.8 * res.rgb_initial and res.inner_losses[-1] < res.inner_losses[0]
    assert math.isclose(float(res.losses["rgb"]), res.rgb_final, rel_tol=1e-6)
    assert res.rendered.shape == res.target.shape == (1, 6, 3, 32, 48)


def test_l_pc_reaches_the_fused_features_and_not_the_inner_loop_copies():
    torch.manual_seed(0)
    batch = _frame(n=150)
    fused, lidar = _fused(batch, requires_grad=True)
    module = RenderingModule(RenderingConfig(iterations=2, downscale=2, max_anchors=200), 8)
    losses = module(fused, batch, lidar)
    assert set(losses) == {"rgb", "pc"} and losses["rgb"].grad_fn is None and losses["pc"].requires_grad
    losses["pc"].backward()
    assert fused.features.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in module.net.parameters())
    # theta_final is a constant: dL_pc / dtheta_0 is exactly sign(theta_0 - theta_final), no second-order path
    theta0 = torch.randn(10, NUM_PARAMS, requires_grad=True)
    seen = []

    def loss_fn(t):
        seen.append(t)
        return (t**2).sum()

    final, _ = refine_parameters(theta0, loss_fn, 3, torch.full((NUM_PARAMS,), 0.1))
    assert final.grad_fn is None and not final.requires_grad
    assert all(t.grad_fn is None and t is not theta0 for t in seen)  # the loop works on detached copies
    (grad,) = torch.autograd.grad(consistency_loss(final, theta0), theta0)
    assert torch.equal(grad, torch.sign(theta0.detach() - final))
    with torch.no_grad():
        mean, total = float(consistency_loss(final, theta0, "mean")), float(consistency_loss(final, theta0))
    assert math.isclose(mean, total / 10, rel_tol=1e-6)


def test_l_rgb_only_row_sends_the_initial_photometric_loss_to_the_network():
    torch.manual_seed(0)
    batch = _frame(n=150)
    fused, lidar = _fused(batch, requires_grad=True)
    module = RenderingModule(RenderingConfig(pc=False, downscale=2, max_anchors=200), 8)
    losses = module(fused, batch, lidar)
    assert set(losses) == {"rgb", "rgb_init"} and torch.equal(losses["rgb"], losses["rgb_init"].detach())
    losses["rgb_init"].backward()
    assert fused.features.grad.abs().sum() > 0


def test_a_frame_without_anchors_gives_a_zero_l_pc_that_still_backpropagates():
    batch = replace(_frame(n=20), points=[torch.zeros(0, 5)])
    feats = torch.zeros(1, 8, *GRID.shape, requires_grad=True)  # nothing non-empty either
    for pc in (True, False):
        losses = RenderingModule(RenderingConfig(pc=pc, iterations=2), 8)(
            SimpleNamespace(features=feats), batch, SimpleNamespace(grid=GRID)
        )
        flows = losses["pc" if pc else "rgb_init"]
        assert torch.isfinite(losses["rgb"]) and flows.requires_grad
        flows.backward()
    assert float(losses["rgb"]) > 0  # black renders against the images


def _small_model_config() -> TACOccConfig:
    c = 8
    image = tiny_image_branch(
        image_size=(64, 96),
        context_channels=c,
        pc_range=RANGE,
        voxel_size=(2.0, 2.0, 2.0),
        depth_max=20.0,
        neck_channels=16,
        depth_net_channels=16,
    )
    lidar = LidarBranchConfig(
        pc_range=RANGE, out_shape=GRID.shape, num_stages=1, z_stride_stages=1, channels=(8, 8), out_channels=c
    )
    fuser = FuserConfig(channels=c)
    head = HeadConfig(in_channels=fuser.out_channels, channels=16, blocks=1, label_shape=(32, 32, 8), fine_hidden=16)
    return TACOccConfig("small", RANGE, (1.0, 1.0, 1.0), image, lidar, fuser, head, LossConfig())


def test_inference_is_identical_with_the_module_on_or_off_and_never_calls_it():
    torch.manual_seed(0)
    cfg = _small_model_config()
    model = TACOcc(cfg).eval()
    frame = _frame(H=64, W=96, n=300)
    batch = replace(frame, labels=torch.zeros(1, 32, 32, 8, dtype=torch.long))
    with torch.no_grad():
        off = model(batch).logits
        model.rendering = RenderingModule(tiny_rendering(max_anchors=100, iterations=1), cfg.fuser.out_channels)
        calls = []
        model.rendering.register_forward_pre_hook(lambda *a: calls.append(1))
        on = model(batch)
    assert torch.equal(off, on.logits) and not calls and on.extra_losses == {}
    model.train()
    out = model(batch)
    assert calls and set(out.extra_losses) == {"rgb", "pc"}


def test_save_render_grid_puts_the_real_views_on_top(tmp_path):
    from PIL import Image

    real = torch.zeros(3, 3, 4, 5)
    real[:, 0] = 1.0  # red
    rendered = torch.zeros(3, 3, 4, 5)
    rendered[:, 2] = 1.0  # blue
    path = tmp_path / "grid.png"
    save_render_grid(path, rendered, real, gap=1)
    img = np.asarray(Image.open(path))
    assert img.shape == (9, 17, 3)
    assert (img[:4, :5] == [255, 0, 0]).all() and (img[5:, :5] == [0, 0, 255]).all() and (img[4] == 255).all()
    with pytest.raises(ValueError, match="rendered and real"):
        save_render_grid(path, rendered[:2], real)
