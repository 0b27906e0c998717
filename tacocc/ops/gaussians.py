"""3D Gaussians: covariance from scale and rotation, and the EWA projection into a camera.

Conventions (gsplat's, so its rasterizer can take our projections as they are):

- A quaternion is ``(w, x, y, z)``, not necessarily normalised (it is normalised here).
- A camera is one ``lidar_to_image`` matrix ``M`` (4, 4) with ``(u d, v d, d, 1) = M @ (x, y, z, 1)``:
  intrinsics and extrinsics in one, as the cache stores them. ``d`` is the depth along the optical axis.
- Pixel ``(i, j)`` (row, column) has its centre at ``(u, v) = (j + 0.5, i + 0.5)``.
- A 2D Gaussian is its mean (pixels), its conic ``(a, b, c)`` = the upper triangle of the inverse 2D
  covariance, so that ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy`` and ``alpha = opacity * exp(-sigma)``.

EWA splatting (Zwicker et al. 2002, as in 3DGS): ``Sigma_2D = J Sigma J^T + eps2d I`` with ``J`` the
Jacobian of ``(u, v)`` at the mean. With the combined matrix, ``p = A x + t`` (``A = M[:3, :3]``) and
``J = [[1/d, 0, -u/d], [0, 1/d, -v/d]] @ A``; ``u`` and ``v`` are clamped to ``[-0.3, 1.3]`` times the image
size inside ``J`` only (gsplat's and 3DGS's guard against huge footprints of Gaussians far off-screen).

The radius cut-off is opacity-aware and exact: a pixel outside the box ``|dx| <= r_x, |dy| <= r_y`` with
``r = sqrt(2 ln(opacity / alpha_min) diag(Sigma_2D))`` has ``alpha < alpha_min`` (the minimum of the
quadratic form at a fixed ``dx`` is ``dx^2 / Sigma_xx``), and the rasterizer drops such contributions
anyway; so culling by tiles changes nothing, and the tiled image equals the dense one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import torch
from torch import Tensor

ALPHA_MIN = 1.0 / 255.0  # contributions below this are skipped (3DGS, gsplat)


def quaternion_to_rotation(quats: Tensor) -> Tensor:
    """(..., 4) quaternions ``(w, x, y, z)``, any norm > 0 -> (..., 3, 3) rotation matrices."""
    if quats.shape[-1] != 4:
        raise ValueError(f"quats must be (..., 4) (w, x, y, z), got {tuple(quats.shape)}")
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, -1).reshape(*q.shape[:-1], 3, 3)


def covariance_3d(scales: Tensor, quats: Tensor) -> Tensor:
    """(N, 3) scales (standard deviations, metres) and (N, 4) quaternions -> (N, 3, 3) ``R S S^T R^T``."""
    if scales.shape[-1] != 3 or scales.shape[:-1] != quats.shape[:-1]:
        raise ValueError(
            f"scales (N, 3) and quats (N, 4) must match, got {tuple(scales.shape)} and {tuple(quats.shape)}"
        )
    rs = quaternion_to_rotation(quats) * scales.unsqueeze(-2)  # R @ diag(s)
    return rs @ rs.transpose(-1, -2)


@dataclass
class ProjectedGaussians:
    """N Gaussians seen by C cameras. ``radii`` (C, N, 2) int64 is 0 where a Gaussian is culled (behind
    the near plane, off the image, or too transparent to show)."""

    means2d: Tensor  # (C, N, 2) pixels (u, v)
    conics: Tensor  # (C, N, 3) (a, b, c)
    depths: Tensor  # (C, N)
    radii: Tensor  # (C, N, 2) int64 half-widths of the footprint box, (0, 0) = culled

    @property
    def visible(self) -> Tensor:
        """(C, N) bool."""
        return (self.radii > 0).all(-1)


def project_gaussians(
    means: Tensor,
    covars: Tensor,
    opacities: Tensor,
    lidar_to_image: Tensor,
    image_hw: Tuple[int, int],
    near: float = 0.1,
    eps2d: float = 0.3,
    alpha_min: float = ALPHA_MIN,
    clip: float = 1.3,
) -> ProjectedGaussians:
    """(N, 3) means, (N, 3, 3) covariances, (N,) opacities in (0, 1], (C, 4, 4) cameras, ``(H, W)`` ->
    `ProjectedGaussians`. Differentiable in means, covariances (and so scales and rotations) and the
    cameras; the radii are integers (no gradient). ``alpha_min <= 0`` keeps every footprint image-wide
    (for gradient checks with no cut-offs)."""
    N = means.shape[0]
    if means.shape != (N, 3) or covars.shape != (N, 3, 3) or opacities.shape != (N,):
        raise ValueError(
            f"means (N, 3), covars (N, 3, 3), opacities (N,) expected, got {tuple(means.shape)}, "
            f"{tuple(covars.shape)}, {tuple(opacities.shape)}"
        )
    if lidar_to_image.dim() != 3 or lidar_to_image.shape[1:] != (4, 4):
        raise ValueError(f"lidar_to_image must be (C, 4, 4), got {tuple(lidar_to_image.shape)}")
    H, W = image_hw
    M = lidar_to_image.to(means.dtype)
    A, t = M[:, :3, :3], M[:, :3, 3]
    p = torch.einsum("cij,nj->cni", A, means) + t[:, None, :]  # (C, N, 3): (u d, v d, d)
    d = p[..., 2]
    in_front = d > near
    d_safe = torch.where(in_front, d, torch.ones_like(d))
    uv = p[..., :2] / d_safe.unsqueeze(-1)
    u_c = uv[..., 0].clamp(-(clip - 1) * W, clip * W)
    v_c = uv[..., 1].clamp(-(clip - 1) * H, clip * H)
    zero = torch.zeros_like(d_safe)
    inv_d = 1.0 / d_safe
    jp = torch.stack(
        [torch.stack([inv_d, zero, -u_c * inv_d], -1), torch.stack([zero, inv_d, -v_c * inv_d], -1)], -2
    )  # (C, N, 2, 3) d(u, v)/dp
    J = jp @ A[:, None]  # (C, N, 2, 3)
    cov2d = J @ covars.unsqueeze(0) @ J.transpose(-1, -2)
    sxx = cov2d[..., 0, 0] + eps2d
    syy = cov2d[..., 1, 1] + eps2d
    sxy = 0.5 * (cov2d[..., 0, 1] + cov2d[..., 1, 0])
    det = (sxx * syy - sxy * sxy).clamp(min=1e-12)
    conics = torch.stack([syy / det, -sxy / det, sxx / det], -1)
    with torch.no_grad():
        radii = _footprint_radii(sxx, syy, opacities, alpha_min, image_hw)
        centre = uv.detach()
        on_image = (
            (centre[..., 0] + radii[..., 0] >= 0)
            & (centre[..., 0] - radii[..., 0] <= W)
            & (centre[..., 1] + radii[..., 1] >= 0)
            & (centre[..., 1] - radii[..., 1] <= H)
        )
        keep = in_front & on_image & (radii > 0).all(-1)
        radii = torch.where(keep.unsqueeze(-1), radii, torch.zeros_like(radii))
    return ProjectedGaussians(uv, conics, d, radii)


def _footprint_radii(
    sxx: Tensor, syy: Tensor, opacities: Tensor, alpha_min: float, image_hw: Tuple[int, int]
) -> Tensor:
    """(C, N) 2D variances and (N,) opacities -> (C, N, 2) int64 box half-widths outside which
    ``alpha < alpha_min``; capped at the image size (enough to cover it from anywhere on it)."""
    H, W = image_hw
    cap = float(2 * (H + W) + 2)
    if alpha_min <= 0:
        r = torch.full((*sxx.shape, 2), cap, dtype=sxx.dtype, device=sxx.device)
    else:
        level = torch.log(opacities.detach().clamp(min=1e-30) / alpha_min)  # sigma at which alpha = alpha_min
        level = level.clamp(min=0.0).unsqueeze(0)
        r = torch.sqrt(2.0 * level.unsqueeze(-1) * torch.stack([sxx, syy], -1).clamp(min=0.0))
        r = torch.where(level.unsqueeze(-1) > 0, r, torch.zeros_like(r))
        # ceil with a hair of slack for rounding, so the box never cuts a contribution >= alpha_min
        r = torch.ceil(r * (1 + 1e-6) + 1e-6).clamp(max=cap)
        r = torch.where(level.unsqueeze(-1) > 0, r, torch.zeros_like(r))
    return r.to(torch.int64)
