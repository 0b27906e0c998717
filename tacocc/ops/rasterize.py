"""Differentiable Gaussian rasterization in pure PyTorch, organised by image tiles (CPU and CUDA).

:func:`rasterize` composites projected Gaussians (:func:`tacocc.ops.gaussians.project_gaussians`) front to
back, per pixel, with the rules of 3DGS / gsplat's kernel:

- ``alpha = min(alpha_max, opacity * exp(-sigma))``; a contribution with ``alpha < alpha_min`` is
  skipped (gsplat also skips ``sigma < 0``, which cannot happen for the positive definite conics that
  :func:`project_gaussians` makes);
- Gaussians are taken in increasing depth; the pixel stops before the first Gaussian that would bring its
  transmittance ``T`` to ``t_min`` or below (that one and all behind it are left out);
- ``colour = sum_i c_i alpha_i T_i + T_final * background`` and ``alpha = 1 - T_final``.

The image is cut into ``tile_size`` squares. Each Gaussian is listed in every tile its footprint box
touches (the box is exact: outside it ``alpha < alpha_min``, see ``gaussians``), the lists are sorted by
depth, and the tiles are processed in chunks: a chunk of ``G`` tiles with at most ``K`` Gaussians each
forms ``G x tile_size^2 x K`` values, chunks are sized to ``max_chunk_elements``. So the work and the memory
follow the tile-Gaussian pairs, not pixels x Gaussians. Each chunk is one autograd node with a
hand-written backward pass (`_Composite`, checked against autograd through the dense reference and against
finite differences); it keeps three chunk-sized tensors for the backward pass, or, with
``checkpoint=True``, none: the chunk is recomputed there, so the memory held between the passes is the
tile lists and the per-pair parameters only, and the peak is one chunk's work.

:func:`rasterize_dense` is the reference: every pixel against every Gaussian, one (H W, N) matrix per camera.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import torch
from torch import Tensor

from .gaussians import ALPHA_MIN
from .precision import common_dtype, without_autocast

ALPHA_MAX = 0.999  # gsplat's cap (3DGS's reference code uses 0.99)
T_MIN = 1e-4  # transmittance cut-off
DEFAULT_CHUNK_ELEMENTS = 1 << 18  # (tile pixels x Gaussians) per chunk; smaller chunks stay in cache


def _check(
    means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, depths: Tensor, radii: Tensor
) -> Tuple[Tensor, Tensor]:
    """Validate shapes; return colours (C, N, K) and opacities (C, N) broadcast over cameras."""
    if means2d.dim() != 3 or means2d.shape[-1] != 2:
        raise ValueError(f"means2d must be (C, N, 2), got {tuple(means2d.shape)}")
    C, N, _ = means2d.shape
    if conics.shape != (C, N, 3) or depths.shape != (C, N) or radii.shape != (C, N, 2):
        raise ValueError(
            f"conics (C, N, 3), depths (C, N), radii (C, N, 2) expected for C={C}, N={N}, got "
            f"{tuple(conics.shape)}, {tuple(depths.shape)}, {tuple(radii.shape)}"
        )
    if colors.dim() == 2:
        colors = colors.unsqueeze(0).expand(C, -1, -1)
    if opacities.dim() == 1:
        opacities = opacities.unsqueeze(0).expand(C, -1)
    if colors.shape[:2] != (C, N) or opacities.shape != (C, N):
        raise ValueError(
            f"colors (N, K) or (C, N, K) and opacities (N,) or (C, N) expected, got "
            f"{tuple(colors.shape)}, {tuple(opacities.shape)}"
        )
    return colors, opacities


def _composite_forward(
    phi: Tensor, psi: Tensor, colors: Tensor, alpha_max: float, alpha_min: float, t_min: float
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One chunk of G tiles, no autograd: pixel features phi (P, 6) = (x^2, y^2, x y, x, y, 1),
    depth-sorted Gaussians as psi (G, 6, K) (see `_quadratic_coefficients`), colours (G, K, channels) ->
    colour (G, P, channels), alpha (G, P), and for the backward pass the weights ``w = alpha T`` (G, P, K),
    the transmittance before each Gaussian ``T`` and ``alpha`` where it has a gradient (0 where it is
    clamped, skipped or past the cut-off).

    ``phi @ psi`` is ``sigma - ln(opacity)`` at every (pixel, Gaussian) pair in one batched matmul instead
    of a dozen elementwise passes, and ``alpha = exp(-(phi @ psi))``."""
    alpha = torch.matmul(phi, psi).neg_().exp_()  # (G, P, K) opacity * exp(-sigma)
    clamped = alpha > alpha_max
    alpha.clamp_(max=alpha_max)
    if alpha_min > 0:
        alpha.masked_fill_(alpha < alpha_min, 0.0)
    t_excl = 1.0 - alpha
    t_incl = torch.cumprod(t_excl, dim=-1)
    t_excl = torch.div(t_incl, t_excl, out=t_excl)  # 1 - alpha >= 1 - alpha_max > 0
    excluded = t_incl <= t_min  # the pixel stops before the first of these
    weights = torch.sub(t_excl, t_incl, out=t_incl).masked_fill_(excluded, 0.0)  # alpha * T
    alpha.masked_fill_(excluded | clamped, 0.0)
    return weights @ colors, weights.sum(-1), weights, t_excl, alpha


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of one chunk with a hand-written backward pass (gsplat's, vectorised):
    with ``dW = dC colours^T + dA``, ``dL/dalpha_i = T_i dW_i - (sum_{j > i} dW_j w_j) / (1 - alpha_i)``
    and ``dL/d(phi psi) = -alpha dL/dalpha``. It keeps three (G, P, K) tensors for the backward pass, or,
    with ``recompute``, none (they are rebuilt from psi and the colours)."""

    @staticmethod
    @without_autocast
    def forward(ctx, phi, psi, colors, alpha_max, alpha_min, t_min, recompute):
        dtype = common_dtype(phi, psi, colors)
        ctx.input_dtypes = (psi.dtype, colors.dtype)
        phi, psi, colors = phi.to(dtype), psi.to(dtype), colors.to(dtype)
        rgb, acc, weights, t_excl, alpha_grad = _composite_forward(phi, psi, colors, alpha_max, alpha_min, t_min)
        ctx.constants = (alpha_max, alpha_min, t_min, recompute)
        if recompute:
            ctx.save_for_backward(phi, psi, colors)
        else:
            ctx.save_for_backward(phi, psi, colors, weights, t_excl, alpha_grad)
        return rgb, acc

    @staticmethod
    @without_autocast
    def backward(ctx, d_rgb, d_acc):
        alpha_max, alpha_min, t_min, recompute = ctx.constants
        if recompute:
            phi, psi, colors = ctx.saved_tensors
            _, _, weights, t_excl, alpha_grad = _composite_forward(phi, psi, colors, alpha_max, alpha_min, t_min)
        else:
            phi, psi, colors, weights, t_excl, alpha_grad = ctx.saved_tensors
        d_colors = weights.transpose(1, 2) @ d_rgb if ctx.needs_input_grad[2] else None
        d_w = (d_rgb @ colors.transpose(1, 2)).add_(d_acc.unsqueeze(-1))  # (G, P, K)
        behind = (d_w * weights).cumsum_(-1)
        total = behind[..., -1:].clone()
        behind = behind.neg_().add_(total)  # sum over j > i of dW_j w_j
        d_alpha = (t_excl * d_w).sub_(behind.div_(1.0 - alpha_grad))
        d_exponent = d_alpha.mul_(alpha_grad).neg_()
        d_psi = torch.matmul(phi.transpose(0, 1), d_exponent)  # (G, 6, K)
        psi_dtype, colors_dtype = ctx.input_dtypes
        d_colors = None if d_colors is None else d_colors.to(colors_dtype)
        return None, d_psi.to(psi_dtype), d_colors, None, None, None, None


def _quadratic_coefficients(means: Tensor, conics: Tensor, opacities: Tensor, valid: Tensor) -> Tensor:
    """(G, K, 2) means relative to the pixel origin of ``phi``, (G, K, 3) conics, (G, K) opacities,
    (G, K) bool (False = padding) -> psi (G, 6, K) with ``phi . psi = sigma - ln(opacity)``:
    ``sigma = 0.5 a (x - mx)^2 + 0.5 c (y - my)^2 + b (x - mx)(y - my)`` expanded in x and y.
    Padding gets a huge constant, so its alpha is exactly 0."""
    mx, my = means[..., 0], means[..., 1]
    a, b, c = conics.unbind(-1)
    const = 0.5 * a * mx * mx + 0.5 * c * my * my + b * mx * my - torch.log(opacities)
    const = torch.where(valid, const, torch.full_like(const, 1e4))
    psi = torch.stack([0.5 * a, 0.5 * c, b, -a * mx - b * my, -c * my - b * mx, const], 1)
    return psi


def _tile_lists(
    means2d: Tensor, depths: Tensor, radii: Tensor, image_hw: Tuple[int, int], tile_size: int
) -> Tuple[Tensor, Tensor, Tensor, Tuple[int, int]]:
    """Which Gaussians touch which tiles, front to back. Returns ``flat_ids`` (I,) (camera * N + gaussian)
    grouped by tile and sorted by depth within each, ``offsets`` (T + 1,) into them for each of the
    ``T = C * tiles_y * tiles_x`` tiles, ``counts`` (T,), and ``(tiles_y, tiles_x)``."""
    C, N, _ = means2d.shape
    H, W = image_hw
    ty_n, tx_n = -(-H // tile_size), -(-W // tile_size)
    dev = means2d.device
    m = means2d.detach().reshape(-1, 2).double()
    r = radii.reshape(-1, 2).double()
    tx0 = torch.floor((m[:, 0] - r[:, 0]) / tile_size).clamp(0, tx_n - 1).long()
    tx1 = torch.floor((m[:, 0] + r[:, 0]) / tile_size).clamp(0, tx_n - 1).long()
    ty0 = torch.floor((m[:, 1] - r[:, 1]) / tile_size).clamp(0, ty_n - 1).long()
    ty1 = torch.floor((m[:, 1] + r[:, 1]) / tile_size).clamp(0, ty_n - 1).long()
    visible = (radii.reshape(-1, 2) > 0).all(-1)
    wx, wy = tx1 - tx0 + 1, ty1 - ty0 + 1
    per_gauss = torch.where(visible, wx * wy, torch.zeros_like(wx))
    order = torch.argsort(depths.detach().reshape(-1), stable=True)  # global depth order
    counts_sorted = per_gauss[order]
    total = int(counts_sorted.sum())
    # repeat each Gaussian once per tile it touches (searchsorted: torch's CPU repeat_interleave stalls
    # on busy thread pools, measured at 5-8 ms for a dozen elements on 2 loaded cores)
    ends = torch.cumsum(counts_sorted, 0)
    slot = torch.arange(total, device=dev)
    row = torch.searchsorted(ends, slot, right=True)
    gid = order[row]
    local = slot - (ends - counts_sorted)[row]
    ty = ty0[gid] + torch.div(local, wx[gid], rounding_mode="floor")
    tx = tx0[gid] + local % wx[gid]
    cam = torch.div(gid, N, rounding_mode="floor")
    tile = (cam * ty_n + ty) * tx_n + tx
    tile, perm = torch.sort(tile, stable=True)  # by tile, keeping the depth order inside each
    flat_ids = gid[perm]
    num_tiles = C * ty_n * tx_n
    counts = torch.bincount(tile, minlength=num_tiles)
    offsets = torch.zeros(num_tiles + 1, dtype=torch.long, device=dev)
    offsets[1:] = torch.cumsum(counts, 0)
    return flat_ids, offsets, counts, (ty_n, tx_n)


def _chunks(counts: Tensor, pixels_per_tile: int, max_elements: int) -> List[Tensor]:
    """Non-empty tiles grouped so that ``len(group) * max count * pixels_per_tile <= max_elements`` (a
    tile larger than that gets a chunk of its own); tiles are taken by decreasing count, so the padding
    to the chunk's largest tile stays small."""
    tiles = torch.nonzero(counts > 0).squeeze(1)
    if tiles.numel() == 0:
        return []
    c = counts[tiles]
    order = torch.argsort(c, descending=True, stable=True)
    tiles, c = tiles[order], c[order].tolist()
    groups, i = [], 0
    while i < len(c):
        per_tile = c[i] * pixels_per_tile  # the first tile of a group is its largest
        n = max(1, max_elements // max(per_tile, 1))
        groups.append(tiles[i : i + n])
        i += n
    return groups


def rasterize(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    depths: Tensor,
    radii: Tensor,
    image_hw: Tuple[int, int],
    tile_size: int = 16,
    background: Optional[Tensor] = None,
    alpha_max: float = ALPHA_MAX,
    alpha_min: float = ALPHA_MIN,
    t_min: float = T_MIN,
    max_chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
    checkpoint: bool = False,
) -> Tuple[Tensor, Tensor]:
    """Tile-based compositing.

    means2d (C, N, 2), conics (C, N, 3), colors (N, K) or (C, N, K), opacities (N,) or (C, N), depths (C, N),
    radii (C, N, 2) int (0 = culled), ``image_hw = (H, W)``, background (K,) or None (zeros) ->
    colour (C, H, W, K) and alpha (C, H, W). Differentiable in means2d, conics, colours and opacities.
    """
    colors, opacities = _check(means2d, conics, colors, opacities, depths, radii)
    C, N, _ = means2d.shape
    H, W = image_hw
    K = colors.shape[-1]
    ts = int(tile_size)
    if ts < 1 or H < 1 or W < 1:
        raise ValueError(f"tile_size and image_hw must be positive, got {tile_size} and {image_hw}")
    dtype, dev = means2d.dtype, means2d.device
    bg = torch.zeros(K, dtype=dtype, device=dev) if background is None else background.to(dtype)
    with torch.no_grad():
        flat_ids, offsets, counts, (ty_n, tx_n) = _tile_lists(means2d, depths, radii, image_hw, ts)
        groups = _chunks(counts, ts * ts, max_chunk_elements)
        local = torch.arange(ts * ts, device=dev)
        # pixel centres relative to their tile's centre: small numbers keep the expanded quadratic exact
        x = (local % ts).to(dtype) + 0.5 - ts / 2
        y = torch.div(local, ts, rounding_mode="floor").to(dtype) + 0.5 - ts / 2
        phi = torch.stack([x * x, y * y, x * y, x, y, torch.ones_like(x)], -1)  # (P, 6)
    m_flat, q_flat = means2d.reshape(C * N, 2), conics.reshape(C * N, 3)
    o_flat, c_flat = opacities.reshape(C * N), colors.reshape(C * N, K)
    num_tiles = C * ty_n * tx_n
    out_rgb = bg.expand(num_tiles, ts * ts, K)
    out_alpha = torch.zeros(num_tiles, ts * ts, dtype=dtype, device=dev)
    if groups:
        rgb_parts, alpha_parts = [], []
        for tiles in groups:
            with torch.no_grad():
                k_max = int(counts[tiles].max())
                slot = offsets[tiles].unsqueeze(1) + torch.arange(k_max, device=dev)
                valid = slot < offsets[tiles + 1].unsqueeze(1)
                ids = flat_ids[slot.clamp(max=flat_ids.numel() - 1)]
                in_cam = tiles % (ty_n * tx_n)
                tile_xy = torch.stack([in_cam % tx_n, torch.div(in_cam, tx_n, rounding_mode="floor")], -1)
                centre = (tile_xy.to(dtype) + 0.5) * ts
            psi = _quadratic_coefficients(m_flat[ids] - centre[:, None, :], q_flat[ids], o_flat[ids], valid)
            rgb, acc = _Composite.apply(phi, psi, c_flat[ids], alpha_max, alpha_min, t_min, checkpoint)
            rgb_parts.append(rgb + (1.0 - acc).unsqueeze(-1) * bg)
            alpha_parts.append(acc)
        index = torch.cat(groups)
        out_rgb = out_rgb.index_copy(0, index, torch.cat(rgb_parts))
        out_alpha = out_alpha.index_copy(0, index, torch.cat(alpha_parts))
    rgb = out_rgb.reshape(C, ty_n, tx_n, ts, ts, K).permute(0, 1, 3, 2, 4, 5).reshape(C, ty_n * ts, tx_n * ts, K)
    alpha = out_alpha.reshape(C, ty_n, tx_n, ts, ts).permute(0, 1, 3, 2, 4).reshape(C, ty_n * ts, tx_n * ts)
    return rgb[:, :H, :W], alpha[:, :H, :W]


def rasterize_dense(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    depths: Tensor,
    radii: Tensor,
    image_hw: Tuple[int, int],
    background: Optional[Tensor] = None,
    alpha_max: float = ALPHA_MAX,
    alpha_min: float = ALPHA_MIN,
    t_min: float = T_MIN,
) -> Tuple[Tensor, Tensor]:
    """The reference: same arguments and result as :func:`rasterize`, every pixel against every visible
    Gaussian of its camera, written out directly (the offsets, the quadratic form, an exclusive cumprod;
    no tiles, no expanded quadratic): memory H W x N per camera."""
    colors, opacities = _check(means2d, conics, colors, opacities, depths, radii)
    C = means2d.shape[0]
    H, W = image_hw
    K = colors.shape[-1]
    dev, dtype = means2d.device, means2d.dtype
    bg = torch.zeros(K, dtype=dtype, device=dev) if background is None else background.to(dtype)
    ys, xs = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
    px, py = xs.reshape(-1, 1).to(dtype) + 0.5, ys.reshape(-1, 1).to(dtype) + 0.5  # (HW, 1)
    rgbs, alphas = [], []
    for cam in range(C):
        vis = torch.nonzero((radii[cam] > 0).all(-1)).squeeze(1)
        vis = vis[torch.argsort(depths[cam, vis].detach(), stable=True)]
        m, q = means2d[cam, vis], conics[cam, vis]
        dx, dy = px - m[:, 0], py - m[:, 1]  # (HW, n)
        sigma = 0.5 * (q[:, 0] * dx * dx + q[:, 2] * dy * dy) + q[:, 1] * dx * dy
        alpha = (opacities[cam, vis] * torch.exp(-sigma)).clamp(max=alpha_max)
        alpha = torch.where((sigma >= 0) & (alpha >= alpha_min), alpha, torch.zeros_like(alpha))
        t_incl = torch.cumprod(1.0 - alpha, dim=1)
        t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], 1)
        w = torch.where(t_incl > t_min, alpha * t_excl, torch.zeros_like(alpha))
        acc = w.sum(1)
        rgbs.append((w @ colors[cam, vis] + (1.0 - acc).unsqueeze(-1) * bg).reshape(H, W, K))
        alphas.append(acc.reshape(H, W))
    return torch.stack(rgbs), torch.stack(alphas)
