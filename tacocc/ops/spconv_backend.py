"""Optional spconv backend for :mod:`tacocc.ops.sparse_conv`, on CUDA only.

spconv is never required: it is imported on first use, and only serves CUDA tensors (its CPU path is
the broken one). Same contract as the torch functions: our weight layout ``(kx, ky, kz, C_in, C_out)``
is converted to spconv's, our parameters are passed through ``torch.func.functional_call`` (so
gradients reach them), and the outputs of a strided conv are reordered to our (batch, x, y, z) order, so
the two backends are interchangeable. ``tests/tacocc/ops/test_spconv_backend.py`` checks that on a
machine with spconv and a GPU.
"""

from __future__ import annotations

import functools
from typing import Optional, Tuple

import torch
from torch import Tensor

from tacocc.ops.sparse_conv import IntOr3, SparseVoxelTensor, _triple, conv_output_shape
from tacocc.ops.voxel_hash import linear_keys


@functools.lru_cache(maxsize=1)
def spconv_unavailable_reason() -> Optional[str]:
    """``None`` when spconv can serve; otherwise why not (no GPU, not installed, fails to import). Cached."""
    if not torch.cuda.is_available():
        return "no CUDA device"
    try:
        import spconv.pytorch  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any import failure means "not usable here"
        return f"spconv does not import: {type(exc).__name__}: {exc}"
    return None


def _to_spconv_weight(weight: Tensor, target_shape: Tuple[int, ...]) -> Tensor:
    """Ours (kx, ky, kz, C_in, C_out) -> the module's layout: HWIO (same) or KRSC (C_out, kx, ky, kz, C_in)."""
    from spconv import constants  # type: ignore[import-not-found]

    k, cin, cout = tuple(weight.shape[:3]), weight.shape[3], weight.shape[4]
    if getattr(constants, "FILTER_HWIO", False) and target_shape == (*k, cin, cout):
        return weight
    if target_shape == (cout, *k, cin):
        return weight.permute(4, 0, 1, 2, 3).contiguous()
    raise NotImplementedError(f"unknown spconv weight layout {target_shape} for ours {tuple(weight.shape)}")


def _require(x: SparseVoxelTensor) -> None:
    reason = spconv_unavailable_reason() or (None if x.features.is_cuda else "the tensor is on the CPU")
    if reason is not None:
        raise RuntimeError(f"the spconv backend needs spconv and CUDA tensors: {reason}")


def _run(x: SparseVoxelTensor, module, weight: Tensor, bias: Optional[Tensor]):
    import spconv.pytorch as sp  # type: ignore[import-not-found]

    module = module.to(x.features.device)
    params = {"weight": _to_spconv_weight(weight, tuple(module.weight.shape))}
    if bias is not None:
        params["bias"] = bias
    st = sp.SparseConvTensor(x.features, x.coords.int(), list(x.spatial_shape), x.batch_size)
    return torch.func.functional_call(module, params, (st,))


def spconv_submanifold_conv3d(
    x: SparseVoxelTensor, weight: Tensor, bias: Optional[Tensor] = None, dilation: IntOr3 = 1
) -> SparseVoxelTensor:
    """:func:`tacocc.ops.sparse_conv.submanifold_conv3d` through spconv's ``SubMConv3d``."""
    _require(x)
    import spconv.pytorch as sp  # type: ignore[import-not-found]

    k = tuple(weight.shape[:3])
    module = sp.SubMConv3d(
        weight.shape[3], weight.shape[4], k, dilation=_triple(dilation, "dilation"), bias=bias is not None
    )
    out = _run(x, module, weight, bias)
    if not torch.equal(out.indices.long(), x.coords):
        raise RuntimeError("spconv changed the submanifold sites")
    return x.replace_features(out.features)


def spconv_sparse_conv3d(
    x: SparseVoxelTensor,
    weight: Tensor,
    bias: Optional[Tensor] = None,
    stride: IntOr3 = 1,
    padding: IntOr3 = 0,
    dilation: IntOr3 = 1,
) -> SparseVoxelTensor:
    """:func:`tacocc.ops.sparse_conv.sparse_conv3d` through spconv's ``SparseConv3d``; rows in our order."""
    _require(x)
    import spconv.pytorch as sp  # type: ignore[import-not-found]

    k = tuple(weight.shape[:3])
    s, p, d = _triple(stride, "stride"), _triple(padding, "padding"), _triple(dilation, "dilation")
    module = sp.SparseConv3d(
        weight.shape[3], weight.shape[4], k, stride=s, padding=p, dilation=d, bias=bias is not None
    )
    out = _run(x, module, weight, bias)
    out_shape = conv_output_shape(x.spatial_shape, k, s, p, d)
    coords = out.indices.long()
    order = torch.argsort(linear_keys(coords, out_shape))
    return SparseVoxelTensor._trusted(out.features[order], coords[order], out_shape, x.batch_size)
