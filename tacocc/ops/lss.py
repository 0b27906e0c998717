"""Lift-Splat (Philion & Fidler, ECCV 2020) view transform: camera frusta lifted at depth bins and pooled
into a voxel volume in the lidar frame, plus lidar depth targets for optional depth supervision.

Camera model. ``lidar_to_image`` is the cache's ``[K 0; 0 1] @ lidar_to_camera`` (B, N, 4, 4): for a
lidar-frame point ``(x, y, z)``, ``M @ (x, y, z, 1) = (u*d, v*d, d, 1)`` with ``d`` the camera z-depth
and ``(u, v)`` continuous image coordinates.

Pixel convention. Image pixel ``(row r, column c)`` covers ``[c, c+1) x [r, r+1)`` in ``(u, v)``, so its
centre is ``(c + 0.5, r + 0.5)``; this is the convention under which the cache's intrinsics are rescaled
(``K *= scale`` keeps the image edges at 0 and W, as OpenCV's resize does). A feature map of
``(Hf, Wf)`` over an ``(H, W)`` image is treated as the same image at a coarser resolution: feature pixel
``(i, j)`` covers ``[j, j+1) * W/Wf`` by ``[i, i+1) * H/Hf`` and is lifted at its centre
``u = (j + 0.5) * W / Wf``, ``v = (i + 0.5) * H / Hf`` (LSS's ``linspace(0, W-1, Wf)`` puts the
corner features on the image border instead; the difference is half a stride). A lidar point at
``(u, v)`` belongs to feature pixel ``(floor(v * Hf / H), floor(u * Wf / W))``.

Depth bins. :func:`depth_bins` gives bin centres ``d_min, d_min + step, ... <= d_max``. A depth belongs to
the nearest bin centre; the outermost bins reach half a gap beyond the first and last centre.

Pooling. :func:`voxel_pool` is the "splat": ``volume[b, :, v] = sum over frustum points p of b that fall in
voxel v of depth_probs[p] * context[pixel(p)]``, with the voxel of a point taken as in
:class:`tacocc.grid.GridSpec` (``floor((p - lower) / size)``, half-open, points outside dropped). It
gathers the kept points once and adds them with a single ``index_add_`` over flattened ``(b, voxel)``
rows; when ``kept points x C`` exceeds ``max_values`` the kept points are split into consecutive chunks
(one ``index_add_`` each). A custom autograd function saves only the inputs and the int64 indices, so a
backward pass never holds more than one chunk of ``(points, C)`` products either. On CPU the sum order is
the points' row-major order, so results are bitwise reproducible; on CUDA ``index_add_`` uses atomics
(order not fixed) unless ``torch.use_deterministic_algorithms(True)``.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from tacocc.grid import GridSpec
from tacocc.ops.precision import without_autocast

DEFAULT_MAX_VALUES = 1 << 24  # (points x channels) products formed at once: 64 MiB in float32


# --- depth bins and frusta ---------------------------------------------------------------------------
def depth_bins(d_min: float, d_max: float, step: float, device=None, dtype=torch.float32) -> Tensor:
    """(D,) bin centres ``d_min + i * step`` for ``i = 0 ..`` while ``<= d_max`` (``d_max`` included when
    ``(d_max - d_min) / step`` is whole): ``depth_bins(1, 50, 1)`` has 50 bins, ``(1, 60, 0.5)`` 119."""
    if not (d_min > 0 and step > 0 and d_max >= d_min):
        raise ValueError(f"depth_bins needs 0 < d_min <= d_max and step > 0, got ({d_min}, {d_max}, {step})")
    count = int((d_max - d_min) / step + 1e-6) + 1
    return d_min + step * torch.arange(count, device=device, dtype=torch.float64).to(dtype)


def _check_matrices(lidar_to_image: Tensor, name: str = "lidar_to_image") -> None:
    if lidar_to_image.dim() != 4 or lidar_to_image.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must be (B, N, 4, 4), got {tuple(lidar_to_image.shape)}")
    last = lidar_to_image[..., 3, :].detach().double()
    expected = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=last.dtype, device=last.device)
    if not torch.allclose(last, expected.expand_as(last), atol=1e-6):
        raise ValueError(f"{name}: the last row of every matrix must be (0, 0, 0, 1) ([K 0; 0 1] @ lidar_to_camera)")


def feature_pixel_centres(
    feat_hw: Tuple[int, int], image_hw: Tuple[int, int], device=None, dtype=torch.float32
) -> Tuple[Tensor, Tensor]:
    """Image coordinates of the feature-pixel centres: ``(u (Wf,), v (Hf,))``, see the module docstring."""
    (hf, wf), (h, w) = feat_hw, image_hw
    u = (torch.arange(wf, device=device, dtype=torch.float64) + 0.5) * (w / wf)
    v = (torch.arange(hf, device=device, dtype=torch.float64) + 0.5) * (h / hf)
    return u.to(dtype), v.to(dtype)


def frustum_points(
    lidar_to_image: Tensor, feat_hw: Tuple[int, int], image_hw: Tuple[int, int], depth_bins: Tensor
) -> Tensor:
    """Frustum points in the lidar frame.

    Args:
        lidar_to_image: (B, N, 4, 4) ``[K 0; 0 1] @ lidar_to_camera`` per camera.
        feat_hw: (Hf, Wf) feature map size; image_hw: (H, W) image size the matrices belong to.
        depth_bins: (D,) camera z-depths in metres.
    Returns:
        (B, N, D, Hf, Wf, 3) points ``M^-1 @ (u*d, v*d, d, 1)`` at feature-pixel centres ``(u, v)``, in the
        dtype of ``lidar_to_image`` (the inverse itself is taken in float64).
    """
    _check_matrices(lidar_to_image)
    if depth_bins.dim() != 1 or depth_bins.numel() == 0:
        raise ValueError(f"depth_bins must be (D,) with D >= 1, got {tuple(depth_bins.shape)}")
    dtype, device = lidar_to_image.dtype, lidar_to_image.device
    u, v = feature_pixel_centres(feat_hw, image_hw, device, dtype)
    d = depth_bins.to(device=device, dtype=dtype)
    D, hf, wf = d.numel(), v.numel(), u.numel()
    uvd = torch.stack(
        [
            (d[:, None, None] * u[None, None, :]).expand(D, hf, wf),
            (d[:, None, None] * v[None, :, None]).expand(D, hf, wf),
            d[:, None, None].expand(D, hf, wf),
        ],
        dim=-1,
    )  # (D, Hf, Wf, 3)
    inv = torch.linalg.inv(lidar_to_image.double()).to(dtype)  # last row stays (0, 0, 0, 1)
    rot, trans = inv[..., :3, :3], inv[..., :3, 3]
    return torch.einsum("bnij,dhwj->bndhwi", rot, uvd) + trans[:, :, None, None, None, :]


# --- the splat -------------------------------------------------------------------------------------
def _voxel_rows(points: Tensor, grid: GridSpec) -> Tuple[Tensor, Tensor]:
    """(B, M, 3) points -> (kept (K,) flat point index into B*M, row (K,) flat ``b * V + voxel``)."""
    B, M, _ = points.shape
    lower = torch.as_tensor(grid.lower, dtype=points.dtype, device=points.device)
    size = torch.as_tensor(grid.size, dtype=points.dtype, device=points.device)
    shape = torch.as_tensor(grid.shape, dtype=points.dtype, device=points.device)
    cell = torch.floor((points.detach() - lower) / size)  # NaN / inf fail the range test below
    inside = ((cell >= 0) & (cell < shape)).all(dim=-1)
    kept = inside.reshape(-1).nonzero().squeeze(1)
    idx = cell.reshape(-1, 3)[kept].long()
    X, Y, Z = grid.shape
    batch = torch.div(kept, M, rounding_mode="floor")
    row = batch * (X * Y * Z) + (idx[:, 0] * Y + idx[:, 1]) * Z + idx[:, 2]
    return kept, row


class _SplatFn(torch.autograd.Function):
    """``out[row[k]] += probs[kept[k]] * context[pixel[k]]`` in chunks; saves inputs + indices only.

    Sums run in at least float32 (half-precision context under autocast is accumulated in float32).
    """

    @staticmethod
    @without_autocast
    def forward(
        ctx, probs: Tensor, context: Tensor, kept: Tensor, pixel: Tensor, row: Tensor, rows_out: int, chunk: int
    ) -> Tensor:
        acc = torch.promote_types(torch.promote_types(probs.dtype, context.dtype), torch.float32)
        out = torch.zeros(rows_out, context.shape[1], dtype=acc, device=context.device)
        for s in range(0, kept.numel(), chunk):
            e = s + chunk
            values = context.index_select(0, pixel[s:e]).to(acc)  # a new (k, C) tensor: scaled in place
            values.mul_(probs.index_select(0, kept[s:e]).to(acc)[:, None])
            out.index_add_(0, row[s:e], values)
        ctx.save_for_backward(probs, context, kept, pixel, row)
        ctx.chunk = chunk
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    @without_autocast
    def backward(ctx, grad_out: Tensor):
        probs, context, kept, pixel, row = ctx.saved_tensors
        grad_probs = torch.zeros_like(probs) if ctx.needs_input_grad[0] else None
        grad_context = torch.zeros_like(context) if ctx.needs_input_grad[1] else None
        acc = grad_out.dtype
        for s in range(0, kept.numel(), ctx.chunk):
            e = s + ctx.chunk
            g = grad_out.index_select(0, row[s:e])  # (k, C)
            if grad_probs is not None:  # kept is unique: a plain assignment
                dots = torch.einsum("kc,kc->k", g, context.index_select(0, pixel[s:e]).to(acc))
                grad_probs[kept[s:e]] = dots.to(probs.dtype)
            if grad_context is not None:
                g.mul_(probs.index_select(0, kept[s:e]).to(acc)[:, None])
                grad_context.index_add_(0, pixel[s:e], g.to(context.dtype))
        return grad_probs, grad_context, None, None, None, None, None


def voxel_pool(
    points: Tensor, depth_probs: Tensor, context: Tensor, grid: GridSpec, max_values: int = DEFAULT_MAX_VALUES
) -> Tuple[Tensor, Tensor]:
    """Splat depth-weighted context features into a voxel volume.

    Args:
        points: (B, N, D, Hf, Wf, 3) frustum points in the grid's frame (:func:`frustum_points`).
        depth_probs: (B, N, D, Hf, Wf) depth distribution per feature pixel (softmax over D).
        context: (B, N, C, Hf, Wf) context features per feature pixel.
        grid: the volume's :class:`GridSpec`, shape (X, Y, Z).
        max_values: at most this many ``(point, channel)`` products are formed at once.
    Returns:
        ``volume`` (B, C, X, Y, Z): ``sum depth_prob * context`` over the points inside each voxel, in
        the inputs' dtype promoted to at least float32 (differentiable in ``depth_probs`` and
        ``context``, not in ``points``), and ``hits`` (B, X, Y, Z) int64: how many frustum points fell
        into each voxel. Points outside the grid (or not finite) are dropped.
    """
    if points.dim() != 6 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, D, Hf, Wf, 3), got {tuple(points.shape)}")
    B, N, D, hf, wf, _ = points.shape
    if tuple(depth_probs.shape) != (B, N, D, hf, wf):
        raise ValueError(f"depth_probs must be {(B, N, D, hf, wf)} to match points, got {tuple(depth_probs.shape)}")
    if context.dim() != 5 or (context.shape[0], context.shape[1], context.shape[3], context.shape[4]) != (B, N, hf, wf):
        raise ValueError(f"context must be (B={B}, N={N}, C, Hf={hf}, Wf={wf}), got {tuple(context.shape)}")
    if max_values < 1:
        raise ValueError(f"max_values must be positive, got {max_values}")
    C = context.shape[2]
    X, Y, Z = grid.shape
    kept, row = _voxel_rows(points.reshape(B, N * D * hf * wf, 3), grid)
    # flat point index (b, n, d, i, j) -> its feature pixel (b, n, i, j)
    pix_per_cam = hf * wf
    cam = torch.div(kept, D * pix_per_cam, rounding_mode="floor")  # b * N + n
    pixel = cam * pix_per_cam + kept % pix_per_cam
    probs = depth_probs.reshape(-1)
    ctx_rows = context.permute(0, 1, 3, 4, 2).reshape(B * N * pix_per_cam, C)
    chunk = max(1, max_values // max(C, 1))
    flat = _SplatFn.apply(probs, ctx_rows, kept, pixel, row, B * X * Y * Z, chunk)
    volume = flat.view(B, X, Y, Z, C).permute(0, 4, 1, 2, 3).contiguous()
    hits = torch.bincount(row, minlength=B * X * Y * Z).view(B, X, Y, Z)
    return volume, hits


# --- depth supervision -----------------------------------------------------------------------------
def _bin_edges(bins: Tensor) -> Tensor:
    """(D,) increasing centres -> (D + 1,) edges: midpoints, and half a gap beyond either end."""
    if bins.numel() < 2 or not bool((bins[1:] > bins[:-1]).all()):
        raise ValueError("depth_bins must hold at least 2 increasing depths")
    mid = 0.5 * (bins[1:] + bins[:-1])
    return torch.cat([bins[:1] - (mid[:1] - bins[:1]), mid, bins[-1:] + (bins[-1:] - mid[-1:])])


def depth_to_bin(depth: Tensor, bins: Tensor) -> Tensor:
    """Depths (any shape) -> long index of the nearest bin centre, or -1 outside the outer edges / NaN."""
    edges = _bin_edges(bins.to(device=depth.device, dtype=torch.float64))
    d = depth.double()
    idx = torch.bucketize(d, edges, right=True) - 1  # edges[i] <= d < edges[i + 1]
    valid = torch.isfinite(d) & (idx >= 0) & (idx < bins.numel())
    return torch.where(valid, idx, torch.full_like(idx, -1))


def lidar_depth_targets(
    points_list: Sequence[Tensor],
    lidar_to_image: Tensor,
    feat_hw: Tuple[int, int],
    image_hw: Tuple[int, int],
    depth_bins: Tensor,
) -> Tensor:
    """Depth-bin targets from lidar returns (BEVDepth-style): the nearest return per feature pixel.

    Args:
        points_list: B tensors (Ni, >=3), lidar-frame points of each sample (columns 0..2 are x, y, z).
        lidar_to_image: (B, N, 4, 4); feat_hw: (Hf, Wf); image_hw: (H, W); depth_bins: (D,) centres.
    Returns:
        (B, N, Hf, Wf) int64: the bin of the smallest camera depth among returns with ``d > 0`` whose
        projection lies in the image and in that feature pixel, or -1 where there is none or it lies
        outside the bins.
    """
    _check_matrices(lidar_to_image)
    B, N = lidar_to_image.shape[:2]
    if len(points_list) != B:
        raise ValueError(f"points_list has {len(points_list)} samples, lidar_to_image {B}")
    (hf, wf), (h, w) = feat_hw, image_hw
    device = lidar_to_image.device
    out = torch.full((B, N, hf, wf), -1, dtype=torch.long, device=device)
    for b, pts in enumerate(points_list):
        if pts.dim() != 2 or pts.shape[1] < 3:
            raise ValueError(f"points_list[{b}] must be (Ni, >=3), got {tuple(pts.shape)}")
        if pts.shape[0] == 0:
            continue
        xyz = pts[:, :3].to(device=device, dtype=torch.float64)
        M = lidar_to_image[b].double()  # (N, 4, 4)
        proj = torch.einsum("nij,pj->npi", M[:, :3, :3], xyz) + M[:, None, :3, 3]  # (N, P, 3)
        d = proj[..., 2]
        u, v = proj[..., 0] / d, proj[..., 1] / d  # inf / NaN behind the camera fail the tests below
        ok = (d > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        col = torch.floor(u * (wf / w)).clamp(0, wf - 1)
        line = torch.floor(v * (hf / h)).clamp(0, hf - 1)
        cam = torch.arange(N, device=device)[:, None].expand_as(d)
        cell = (cam * hf * wf + line.nan_to_num(0).long() * wf + col.nan_to_num(0).long())[ok]
        nearest = torch.full((N * hf * wf,), float("inf"), dtype=torch.float64, device=device)
        nearest.scatter_reduce_(0, cell, d[ok], reduce="amin")
        out[b] = depth_to_bin(nearest, depth_bins).view(N, hf, wf)
    return out


def depth_loss(depth_logits: Tensor, targets: Tensor) -> Tensor:
    """Cross-entropy of (B, N, D, Hf, Wf) logits against (B, N, Hf, Wf) bin targets, ignoring -1.

    The mean over labelled pixels; 0 (still connected to the graph) when no pixel is labelled.
    """
    if depth_logits.dim() != 5:
        raise ValueError(f"depth_logits must be (B, N, D, Hf, Wf), got {tuple(depth_logits.shape)}")
    B, N, D, hf, wf = depth_logits.shape
    if tuple(targets.shape) != (B, N, hf, wf):
        raise ValueError(f"targets must be {(B, N, hf, wf)}, got {tuple(targets.shape)}")
    if targets.numel() and int(targets.max()) >= D:
        raise ValueError(f"targets hold bin {int(targets.max())} but the logits have {D} bins")
    if not bool((targets >= 0).any()):
        return depth_logits.sum() * 0.0
    logits = depth_logits.reshape(B * N, D, hf, wf)
    return F.cross_entropy(logits.float(), targets.reshape(B * N, hf, wf), ignore_index=-1)
