"""Optional gsplat backend for :func:`tacocc.ops.rasterize.rasterize`, on CUDA only.

gsplat is never required: it is imported on first use and only serves CUDA tensors (it JIT-compiles CUDA
kernels and its torch reference still calls them). It takes our projections as they are (same conic
layout, pixel centres at +0.5, depth-sorted tile lists): only the compositing runs in gsplat
(``isect_tiles`` -> ``isect_offset_encode`` -> ``rasterize_to_pixels``), so the two backends compute the
same function on the same inputs. gsplat's kernel hard-codes alpha cap 0.999, alpha_min 1/255 and the
transmittance cut-off 1e-4, which are our defaults; our footprint radii are exact (see
``tacocc.ops.gaussians``), so gsplat's extra per-tile pixels add nothing. gsplat computes in float32.
``tests/tacocc/ops/test_rasterize.py`` checks it against ours on a machine with gsplat and a GPU.
"""

from __future__ import annotations

import functools
from typing import Optional, Tuple

import torch
from torch import Tensor


@functools.lru_cache(maxsize=1)
def gsplat_unavailable_reason() -> Optional[str]:
    """``None`` when gsplat can serve; otherwise why not (no GPU, not installed, fails to import). Cached."""
    if not torch.cuda.is_available():
        return "no CUDA device"
    try:
        import gsplat  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any import failure means "not usable here"
        return f"gsplat does not import: {type(exc).__name__}: {exc}"
    return None


def _per_axis_radii() -> bool:
    """gsplat >= 1.5 takes (C, N, 2) radii; before, (C, N)."""
    import gsplat

    parts = str(getattr(gsplat, "__version__", "0")).split(".")
    try:
        major, minor = int(parts[0]), int(parts[1]) if len(parts) > 1 else 0
    except ValueError:
        return True
    return (major, minor) >= (1, 5)


def rasterize_gsplat(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    depths: Tensor,
    radii: Tensor,
    image_hw: Tuple[int, int],
    tile_size: int = 16,
    background: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """Same arguments and result as :func:`tacocc.ops.rasterize.rasterize` (default thresholds), on CUDA."""
    reason = gsplat_unavailable_reason() or (None if means2d.is_cuda else "the tensors are on the CPU")
    if reason is not None:
        raise RuntimeError(f"the gsplat backend needs gsplat and CUDA tensors: {reason}")
    from gsplat import isect_offset_encode, isect_tiles, rasterize_to_pixels  # type: ignore[import-not-found]

    C, N, _ = means2d.shape
    H, W = image_hw
    dtype = means2d.dtype
    if colors.dim() == 2:
        colors = colors.unsqueeze(0).expand(C, -1, -1)
    if opacities.dim() == 1:
        opacities = opacities.unsqueeze(0).expand(C, -1)
    r = radii.to(torch.int32)
    if not _per_axis_radii():
        r = r.amax(-1)
    tile_w, tile_h = -(-W // tile_size), -(-H // tile_size)
    m2d = means2d.float().contiguous()
    _, isect_ids, flatten_ids = isect_tiles(
        m2d.detach(), r.contiguous(), depths.detach().float().contiguous(), tile_size, tile_w, tile_h
    )
    offsets = isect_offset_encode(isect_ids, C, tile_w, tile_h)
    bg = None if background is None else background.float().expand(C, -1).contiguous()
    rgb, alpha = rasterize_to_pixels(
        m2d,
        conics.float().contiguous(),
        colors.float().contiguous(),
        opacities.float().contiguous(),
        W,
        H,
        tile_size,
        offsets,
        flatten_ids,
        backgrounds=bg,
    )
    return rgb.to(dtype), alpha[..., 0].to(dtype)
