"""The tile rasterizer against a per-pixel loop (gsplat's kernel, written out), closed forms, finite
differences, and the dense reference."""

from __future__ import annotations

import math

import pytest
import torch

from tacocc.ops.gaussians import ALPHA_MIN, covariance_3d, project_gaussians
from tacocc.ops.gsplat_backend import gsplat_unavailable_reason, rasterize_gsplat
from tacocc.ops.rasterize import rasterize, rasterize_dense

F64 = torch.float64


def _camera(f, cx, cy, shift=0.0, dtype=F64):
    M = torch.eye(4, dtype=dtype)
    M[:3, :3] = torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]], dtype=dtype)
    M[0, 3] = shift * f
    return M


def _scene(n=30, seed=0, dtype=F64, hw=(20, 28)):
    """n Gaussians in front of two cameras: means, log-scales, quaternions, opacity logits, colours."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([1.0, 0.8, 0.5]) + torch.tensor([0.0, 0.0, 6.0])
    log_s = torch.rand(n, 3, generator=g) * 0.8 - 1.8
    quats = torch.randn(n, 4, generator=g)
    logit_o = torch.randn(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    H, W = hw
    cams = torch.stack([_camera(20.0, W / 2, H / 2), _camera(20.0, W / 2, H / 2, shift=0.6)])
    return [t.to(dtype) for t in (means, log_s, quats, logit_o, colors)], cams.to(dtype)


def _project(params, cams, hw, alpha_min=ALPHA_MIN):
    means, log_s, quats, logit_o, colors = params
    op = torch.sigmoid(logit_o)
    proj = project_gaussians(means, covariance_3d(log_s.exp(), quats), op, cams, hw, alpha_min=alpha_min)
    return proj, op, colors


def _loop_reference(proj, colors, opacities, hw, background, alpha_max=0.999, alpha_min=ALPHA_MIN, t_min=1e-4):
    """gsplat's per-pixel kernel as a plain loop: depth order, skip sigma < 0 or alpha < alpha_min, stop
    before the Gaussian that brings T to t_min or below."""
    H, W = hw
    C, N = proj.depths.shape
    out = torch.zeros(C, H, W, 3, dtype=F64)
    acc = torch.zeros(C, H, W, dtype=F64)
    for c in range(C):
        order = [int(i) for i in torch.argsort(proj.depths[c]) if proj.visible[c, i]]
        for i in range(H):
            for j in range(W):
                T, rgb = 1.0, torch.zeros(3, dtype=F64)
                for g in order:
                    dx = j + 0.5 - float(proj.means2d[c, g, 0])
                    dy = i + 0.5 - float(proj.means2d[c, g, 1])
                    a, b, cc = (float(v) for v in proj.conics[c, g])
                    sigma = 0.5 * (a * dx * dx + cc * dy * dy) + b * dx * dy
                    alpha = min(alpha_max, float(opacities[g]) * math.exp(-sigma))
                    if sigma < 0 or alpha < alpha_min:
                        continue
                    if T * (1 - alpha) <= t_min:
                        break
                    rgb += alpha * T * colors[g]
                    T *= 1 - alpha
                out[c, i, j] = rgb + T * background
                acc[c, i, j] = 1 - T
    return out, acc


def test_tiled_and_dense_equal_the_per_pixel_loop():
    hw = (14, 19)
    params, cams = _scene(n=12, hw=hw)
    with torch.no_grad():
        proj, op, colors = _project(params, cams, hw)
        bg = torch.tensor([0.2, 0.1, 0.4], dtype=F64)
        ref_rgb, ref_acc = _loop_reference(proj, colors, op, hw, bg)
        assert ref_acc.max() > 0.5  # the case is not empty
        args = (proj.means2d, proj.conics, colors, op, proj.depths, proj.radii, hw)
        for tile, chunk in (
            (16, 1 << 18),
            (5, 1 << 18),
            (4, 10),
        ):  # tiles that do not divide the image; one tile per chunk
            rgb, acc = rasterize(*args, tile_size=tile, background=bg, max_chunk_elements=chunk)
            assert torch.allclose(rgb, ref_rgb, atol=1e-12) and torch.allclose(acc, ref_acc, atol=1e-12)
        rgb, acc = rasterize_dense(*args, background=bg)
        assert torch.allclose(rgb, ref_rgb, atol=1e-12) and torch.allclose(acc, ref_acc, atol=1e-12)


def test_a_single_gaussian_renders_its_analytic_footprint():
    f, d, s, op, H, W = 40.0, 8.0, 0.5, 0.7, 33, 47
    cam = _camera(f, 20.3, 15.6)[None]
    proj = project_gaussians(
        torch.tensor([[0.0, 0.0, d]], dtype=F64),
        (s * s * torch.eye(3, dtype=F64))[None],
        torch.tensor([op], dtype=F64),
        cam,
        (H, W),
    )
    color = torch.tensor([[0.9, 0.5, 0.1]], dtype=F64)
    rgb, acc = rasterize(
        proj.means2d, proj.conics, color, torch.tensor([op], dtype=F64), proj.depths, proj.radii, (H, W), tile_size=8
    )
    var = (f * s / d) ** 2 + 0.3
    ys, xs = torch.meshgrid(torch.arange(H, dtype=F64) + 0.5, torch.arange(W, dtype=F64) + 0.5, indexing="ij")
    expected = op * torch.exp(-((xs - 20.3) ** 2 + (ys - 15.6) ** 2) / (2 * var))
    expected = torch.where(expected >= ALPHA_MIN, expected, torch.zeros_like(expected))
    assert torch.allclose(acc[0], expected, atol=1e-12)
    assert torch.allclose(rgb[0], expected[..., None] * color[0], atol=1e-12)
    # the footprint: a disc of radius sqrt(2 var ln(op / alpha_min)) pixels, cut nowhere else
    assert (acc[0] > 0).sum() == (((xs - 20.3) ** 2 + (ys - 15.6) ** 2) <= 2 * var * math.log(op / ALPHA_MIN)).sum()


def test_depth_order_decides_who_is_in_front():
    H, W = 9, 9
    means2d = torch.tensor([[[4.5, 4.5], [4.5, 4.5]]], dtype=F64)
    conics = torch.tensor([[[0.1, 0.0, 0.1], [0.1, 0.0, 0.1]]], dtype=F64)
    colors = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    op = torch.tensor([0.9, 0.9], dtype=F64)
    radii = torch.full((1, 2, 2), 20, dtype=torch.long)

    def centre(depths):
        rgb, acc = rasterize(means2d, conics, colors, op, torch.tensor([depths], dtype=F64), radii, (H, W), tile_size=4)
        return rgb[0, 4, 4]

    red_front, blue_front = centre([1.0, 2.0]), centre([2.0, 1.0])
    # front: alpha 0.9; behind: 0.9 of the remaining 0.1
    assert torch.allclose(red_front, torch.tensor([0.9, 0.0, 0.09], dtype=F64))
    assert torch.allclose(blue_front, torch.tensor([0.09, 0.0, 0.9], dtype=F64))
    # the order of the inputs does not matter, only the depths
    perm = [1, 0]
    rgb, _ = rasterize(
        means2d[:, perm],
        conics[:, perm],
        colors[perm],
        op[perm],
        torch.tensor([[2.0, 1.0]], dtype=F64),
        radii[:, perm],
        (H, W),
        tile_size=4,
    )
    assert torch.allclose(rgb[0, 4, 4], red_front)


def test_alpha_cap_and_transmittance_cut_off_counted_by_hand():
    n = 3
    means2d = torch.full((1, n, 2), 0.5, dtype=F64)
    conics = torch.full((1, n, 3), 0.0, dtype=F64)  # flat: alpha = opacity everywhere
    colors = torch.eye(3, dtype=F64)
    radii = torch.full((1, n, 2), 4, dtype=torch.long)
    depths = torch.tensor([[1.0, 2.0, 3.0]], dtype=F64)
    rgb, acc = rasterize(means2d, conics, colors, torch.ones(n, dtype=F64), depths, radii, (1, 1))
    # opacity 1 -> alpha capped at 0.999; the second would leave T = 1e-6 <= 1e-4: the pixel stops there
    assert torch.allclose(rgb[0, 0, 0], torch.tensor([0.999, 0.0, 0.0], dtype=F64)) and math.isclose(acc.item(), 0.999)
    rgb, _ = rasterize(means2d, conics, colors, torch.tensor([0.99, 0.9, 0.5], dtype=F64), depths, radii, (1, 1))
    # T: 1 -> 0.01 -> 0.001 -> 0.0005 (> 1e-4, so all three count)
    assert torch.allclose(rgb[0, 0, 0], torch.tensor([0.99, 0.9 * 0.01, 0.5 * 0.001], dtype=F64))


def test_gradients_match_finite_differences_in_float64():
    hw = (8, 10)
    params, cams = _scene(n=6, seed=3, hw=hw)
    params = [p.requires_grad_(True) for p in params]
    g = torch.Generator().manual_seed(7)
    w_rgb, w_acc = torch.randn(2, *hw, 3, dtype=F64, generator=g), torch.randn(2, *hw, dtype=F64, generator=g)

    def render(means, log_s, quats, logit_o, colors):  # a random projection of both outputs: one backward pass
        proj, op, colors = _project((means, log_s, quats, logit_o, colors), cams, hw, alpha_min=0.0)
        rgb, acc = rasterize(
            proj.means2d, proj.conics, colors, op, proj.depths, proj.radii, hw, tile_size=4, alpha_min=0.0, t_min=0.0
        )
        return (rgb * w_rgb).sum() + (acc * w_acc).sum()

    # means, scales, rotations, opacities and colours, each element by central differences
    assert torch.autograd.gradcheck(render, params, eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("checkpoint", [False, True])
def test_gradients_with_the_cut_offs_equal_autograd_through_the_dense_reference(checkpoint):
    hw = (20, 28)
    params, cams = _scene(n=40, seed=4, hw=hw)
    params = [p.requires_grad_(True) for p in params]
    proj, op, colors = _project(params, cams, hw)
    args = (proj.means2d, proj.conics, colors, op, proj.depths, proj.radii, hw)
    w = torch.randn(2, *hw, 3, dtype=F64, generator=torch.Generator().manual_seed(5))
    grads = []
    for rgb, acc in (
        rasterize(*args, tile_size=8, max_chunk_elements=2000, checkpoint=checkpoint),
        rasterize_dense(*args),
    ):
        grads.append(torch.autograd.grad((rgb * w).sum() + acc.sum(), params, retain_graph=True))
    for ours, ref in zip(*grads):
        assert torch.allclose(ours, ref, atol=1e-10), (ours - ref).abs().max()
    assert all(g.abs().sum() > 0 for g in grads[0])


def test_an_empty_image_is_the_background():
    bg = torch.tensor([0.1, 0.2, 0.3])
    rgb, acc = rasterize(
        torch.zeros(2, 0, 2),
        torch.zeros(2, 0, 3),
        torch.zeros(0, 3),
        torch.zeros(0),
        torch.zeros(2, 0),
        torch.zeros(2, 0, 2, dtype=torch.long),
        (5, 7),
        background=bg,
    )
    assert rgb.shape == (2, 5, 7, 3) and torch.equal(rgb, bg.expand(2, 5, 7, 3)) and not acc.any()


def test_bad_shapes_are_errors():
    with pytest.raises(ValueError, match="means2d"):
        rasterize(
            torch.zeros(3, 2),
            torch.zeros(3, 3),
            torch.zeros(3, 3),
            torch.zeros(3),
            torch.zeros(3),
            torch.zeros(3, 2),
            (4, 4),
        )
    with pytest.raises(ValueError, match="colors"):
        rasterize(
            torch.zeros(1, 3, 2),
            torch.zeros(1, 3, 3),
            torch.zeros(2, 3),
            torch.zeros(3),
            torch.zeros(1, 3),
            torch.zeros(1, 3, 2),
            (4, 4),
        )


def test_gsplat_backend_refuses_cpu_tensors():
    with pytest.raises(RuntimeError, match="gsplat backend needs"):
        rasterize_gsplat(
            torch.zeros(1, 0, 2),
            torch.zeros(1, 0, 3),
            torch.zeros(0, 3),
            torch.zeros(0),
            torch.zeros(1, 0),
            torch.zeros(1, 0, 2, dtype=torch.long),
            (4, 4),
        )


@pytest.mark.skipif(
    gsplat_unavailable_reason() is not None, reason=f"needs gsplat and a CUDA device: {gsplat_unavailable_reason()}"
)
def test_gsplat_equals_ours_on_cuda():
    hw = (40, 56)
    params, cams = _scene(n=200, seed=6, dtype=torch.float32, hw=hw)
    params = [p.cuda().requires_grad_(True) for p in params]
    proj, op, colors = _project(params, cams.cuda(), hw)
    args = (proj.means2d, proj.conics, colors, op, proj.depths, proj.radii, hw)
    outs = [rasterize(*args), rasterize_gsplat(*args)]
    assert torch.allclose(outs[0][0], outs[1][0], atol=1e-4) and torch.allclose(outs[0][1], outs[1][1], atol=1e-4)
    grads = [torch.autograd.grad(o[0].square().sum(), params, retain_graph=True) for o in outs]
    for ours, theirs in zip(*grads):
        assert torch.allclose(ours, theirs, atol=1e-3, rtol=1e-2)
