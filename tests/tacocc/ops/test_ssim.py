"""SSIM / D-SSIM / L_rgb against a per-pixel loop and hand-worked values."""

from __future__ import annotations

import math

import pytest
import torch

from tacocc.ops.ssim import C1, C2, dssim, gaussian_window, photometric_loss, ssim_map

F64 = torch.float64


def test_window_is_a_normalised_gaussian():
    w = gaussian_window(11, 1.5, F64)
    assert w.shape == (11, 11) and math.isclose(float(w.sum()), 1.0, rel_tol=1e-12)
    assert torch.allclose(w, w.T) and torch.allclose(w, w.flip(0))
    # ratio of centre to a neighbour along one axis: exp(1 / (2 sigma^2))
    assert math.isclose(float(w[5, 5] / w[5, 6]), math.exp(1 / (2 * 1.5**2)), rel_tol=1e-12)
    with pytest.raises(ValueError, match="odd"):
        gaussian_window(10)


def _loop_ssim(x, y, size=11, sigma=1.5):
    """Per pixel, per channel: weighted moments over the window, zero outside the image."""
    B, C, H, W = x.shape
    w = gaussian_window(size, sigma, F64)
    r = size // 2
    out = torch.zeros_like(x)
    for b in range(B):
        for c in range(C):
            for i in range(H):
                for j in range(W):
                    mx = my = sxx = syy = sxy = 0.0
                    for di in range(-r, r + 1):
                        for dj in range(-r, r + 1):
                            ii, jj = i + di, j + dj
                            if 0 <= ii < H and 0 <= jj < W:
                                k = float(w[di + r, dj + r])
                                a, bb = float(x[b, c, ii, jj]), float(y[b, c, ii, jj])
                                mx += k * a
                                my += k * bb
                                sxx += k * a * a
                                syy += k * bb * bb
                                sxy += k * a * bb
                    vx, vy, cxy = sxx - mx * mx, syy - my * my, sxy - mx * my
                    out[b, c, i, j] = ((2 * mx * my + C1) * (2 * cxy + C2)) / (
                        (mx * mx + my * my + C1) * (vx + vy + C2)
                    )
    return out


def test_ssim_map_equals_the_loop_with_zero_padding():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 2, 9, 12, dtype=F64, generator=g)
    y = (x + 0.2 * torch.randn(1, 2, 9, 12, dtype=F64, generator=g)).clamp(0, 1)
    assert torch.allclose(ssim_map(x, y), _loop_ssim(x, y), atol=1e-12)


def test_identical_images_have_zero_dssim_and_noise_raises_it():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 16, 16, dtype=F64, generator=g)
    assert torch.allclose(ssim_map(x, x), torch.ones_like(x))
    assert abs(float(dssim(x, x))) < 1e-12
    noisy = [(x + s * torch.randn(x.shape, dtype=F64, generator=g)).clamp(0, 1) for s in (0.05, 0.2)]
    d = [float(dssim(n, x)) for n in noisy]
    assert 0 < d[0] < d[1] < 2


def test_photometric_loss_is_0p8_l1_plus_0p2_dssim_over_valid_pixels():
    g = torch.Generator().manual_seed(2)
    x, y = torch.rand(1, 3, 12, 12, dtype=F64, generator=g), torch.rand(1, 3, 12, 12, dtype=F64, generator=g)
    valid = torch.zeros(1, 12, 12, dtype=torch.bool)
    valid[:, 4:, :] = True  # the top third is sky
    l1 = (x - y).abs()[:, :, 4:, :].mean()
    s = ssim_map(x, y)[:, :, 4:, :].mean()
    assert torch.allclose(photometric_loss(x, y, valid), 0.8 * l1 + 0.2 * (1 - s))
    # what the sky pixels hold changes only the SSIM windows that reach into them, never the L1 part
    y2 = y.clone()
    y2[:, :, :4] = 0.0
    assert torch.allclose(0.8 * (x - y2).abs()[:, :, 4:].mean(), 0.8 * l1)
    assert torch.allclose(photometric_loss(x, y, None), 0.8 * (x - y).abs().mean() + 0.2 * (1 - ssim_map(x, y).mean()))


def test_dssim_gradient_matches_finite_differences():
    g = torch.Generator().manual_seed(3)
    x = torch.rand(1, 1, 7, 8, dtype=F64, generator=g).requires_grad_(True)
    y = torch.rand(1, 1, 7, 8, dtype=F64, generator=g)
    valid = torch.rand(1, 7, 8, generator=g) > 0.3
    assert torch.autograd.gradcheck(lambda t: photometric_loss(t, y, valid), (x,))


def test_bad_shapes_are_errors():
    with pytest.raises(ValueError, match="ssim"):
        ssim_map(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 5))
    with pytest.raises(ValueError, match="valid"):
        dssim(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 4), torch.ones(1, 4, 5, dtype=torch.bool))
