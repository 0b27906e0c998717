"""SSIM with a Gaussian window, D-SSIM, and the photometric loss of the rendering module.

SSIM (Wang et al. 2004) as 3DGS computes it: local means, variances and covariance from a normalised
``window x window`` Gaussian (sigma 1.5 for 11 x 11), each channel on its own, zero padding so the map
keeps the image size, ``C1 = (0.01 L)^2``, ``C2 = (0.03 L)^2`` for data range ``L = 1``.
D-SSIM is ``1 - SSIM`` (3DGS's and COLMAP-free 3DGS's code; some papers halve it).

:func:`photometric_loss` is the paper's Formula 3: ``L_rgb = (1 - lambda) L1 + lambda D-SSIM`` with
lambda 0.2, both terms averaged over valid (non-sky) pixels only.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

C1 = 0.01**2
C2 = 0.03**2


def gaussian_window(
    size: int = 11, sigma: float = 1.5, dtype: torch.dtype = torch.float32, device: Optional[torch.device] = None
) -> Tensor:
    """(size, size) Gaussian weights summing to 1."""
    if size < 1 or size % 2 == 0 or sigma <= 0:
        raise ValueError(f"window size must be odd and positive and sigma > 0, got {size}, {sigma}")
    x = torch.arange(size, dtype=torch.float64, device=device) - size // 2
    g = torch.exp(-x * x / (2.0 * sigma * sigma))
    g = g / g.sum()
    return torch.outer(g, g).to(dtype)


def ssim_map(x: Tensor, y: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """(B, C, H, W) images in [0, 1] -> (B, C, H, W) local SSIM."""
    if x.shape != y.shape or x.dim() != 4:
        raise ValueError(f"ssim needs two (B, C, H, W) images of one shape, got {tuple(x.shape)} and {tuple(y.shape)}")
    C = x.shape[1]
    w = gaussian_window(window, sigma, x.dtype, x.device).expand(C, 1, window, window)
    pad = window // 2

    def blur(t: Tensor) -> Tensor:
        return F.conv2d(t, w, padding=pad, groups=C)

    mu_x, mu_y = blur(x), blur(y)
    mu_xx, mu_yy, mu_xy = mu_x * mu_x, mu_y * mu_y, mu_x * mu_y
    s_xx = blur(x * x) - mu_xx
    s_yy = blur(y * y) - mu_yy
    s_xy = blur(x * y) - mu_xy
    return ((2 * mu_xy + C1) * (2 * s_xy + C2)) / ((mu_xx + mu_yy + C1) * (s_xx + s_yy + C2))


def _masked_mean(values: Tensor, valid: Optional[Tensor]) -> Tensor:
    """(B, C, H, W) values, (B, H, W) bool or None -> the mean over valid pixels and all channels."""
    if valid is None:
        return values.mean()
    if valid.shape != (values.shape[0], *values.shape[2:]):
        raise ValueError(
            f"valid mask must be (B, H, W) = {(values.shape[0], *values.shape[2:])}, got {tuple(valid.shape)}"
        )
    w = valid.unsqueeze(1).to(values.dtype)
    denom = (w.sum() * values.shape[1]).clamp(min=1.0)
    return (values * w).sum() / denom


def dssim(x: Tensor, y: Tensor, valid: Optional[Tensor] = None, window: int = 11, sigma: float = 1.5) -> Tensor:
    """``1 - mean SSIM`` over valid pixels; (B, C, H, W) images, (B, H, W) bool mask or None -> scalar."""
    return 1.0 - _masked_mean(ssim_map(x, y, window, sigma), valid)


def photometric_loss(
    rendered: Tensor,
    target: Tensor,
    valid: Optional[Tensor] = None,
    lambda_dssim: float = 0.2,
    window: int = 11,
    sigma: float = 1.5,
) -> Tensor:
    """``(1 - lambda) L1 + lambda D-SSIM`` over valid pixels: (B, 3, H, W) images, (B, H, W) bool -> scalar.
    The SSIM windows still see the invalid pixels of both images; only the averages skip them."""
    if rendered.shape != target.shape:
        raise ValueError(f"rendered {tuple(rendered.shape)} and target {tuple(target.shape)} must match")
    l1 = _masked_mean((rendered - target).abs(), valid)
    return (1.0 - lambda_dssim) * l1 + lambda_dssim * dssim(rendered, target, valid, window, sigma)
