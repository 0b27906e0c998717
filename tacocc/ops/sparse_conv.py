"""Sparse 3D convolution in pure PyTorch: a sparse voxel tensor, rulebooks, submanifold and strided conv.

Why our own: spconv's CPU path is broken (its backward asks for a CUDA stream; its scatter-add gives
wrong results with more than one thread). This one is gather -> matmul -> scatter over a *rulebook*: for
every kernel offset ``j`` the pairs ``(in_idx, out_idx)`` of input rows that feed output rows through
``W[j]``. The pairs are found by hashing voxel coordinates (:mod:`tacocc.ops.voxel_hash`).

Semantics (cross-correlation, as ``torch.nn.functional.conv3d`` on the densified tensor):

- submanifold: output sites = input sites;
  ``out[p] = sum_j W[j]^T in[p + (k_j - c) * dilation]`` with ``c = (kernel - 1) / 2`` (odd kernels).
- strided ("regular"): output sites = every output voxel that some active input reaches;
  ``out[p] = sum_j W[j]^T in[p * stride - padding + k_j * dilation]``.
  Output coordinates are sorted by (batch, x, y, z).

Weight layout: ``(kx, ky, kz, C_in, C_out)`` (spconv 1.x's layout; offset ``j`` is row-major over
``(kx, ky, kz)``). The dense equivalent is ``weight.permute(4, 3, 0, 1, 2)`` for ``F.conv3d`` on
``to_dense()`` (B, C, X, Y, Z). A checkpoint from a network whose coordinates are ``(b, z, y, x)``
(mmdet3d / OpenOccupancy) needs its kernel axes reversed: ``w.permute(2, 1, 0, 3, 4)``.

Determinism. Within one kernel offset every output row receives at most one contribution and every
input row gives at most one, so the ``index_add_`` scatters never collide and offsets are summed in a
fixed order: forward and input gradients do not depend on the thread count. The weight gradient is a
long reduction (``A^T B`` over all pairs) that BLAS splits across threads, exactly as in torch's own
``conv3d`` backward; under ``torch.use_deterministic_algorithms(True)`` it is computed in fixed chunks
with a fixed summation tree instead (slower, bitwise reproducible across thread counts).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from tacocc.ops.precision import common_dtype, without_autocast
from tacocc.ops.voxel_hash import build_voxel_table, check_coords, linear_keys, lookup_neighbours

Int3 = Tuple[int, int, int]
IntOr3 = Union[int, Sequence[int]]

_MIN_GEMM_ROWS = 32  # fewer rows make BLAS split the (short) contraction across threads
_ATB_CHUNKS = 64  # deterministic weight gradient: fixed number of partial products


def _triple(v: IntOr3, name: str) -> Int3:
    t = (int(v),) * 3 if isinstance(v, int) else tuple(int(x) for x in v)
    if len(t) != 3:
        raise ValueError(f"{name} must be an int or 3 ints, got {v}")
    return t  # type: ignore[return-value]


@dataclass
class SparseVoxelTensor:
    """Features on the active voxels of a batch of grids.

    features: (N, C); coords: (N, 4) int64 ``(batch, x, y, z)``, unique, inside
    ``[0, batch_size) x spatial_shape``; ``cache`` holds rulebooks and lookup tables for these sites
    and is shared by tensors on the same sites (see :meth:`replace_features`).
    """

    features: Tensor
    coords: Tensor
    spatial_shape: Int3
    batch_size: int
    cache: Dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.spatial_shape = check_coords(self.coords, self.spatial_shape, "coords", self.batch_size)
        self.coords = self.coords.long()
        if self.features.dim() != 2 or self.features.shape[0] != self.coords.shape[0]:
            raise ValueError(
                f"features must be (N, C) with N = {self.coords.shape[0]} coords, got {tuple(self.features.shape)}"
            )
        if self.features.device != self.coords.device:
            raise ValueError(f"features on {self.features.device}, coords on {self.coords.device}")
        keys = linear_keys(self.coords, self.spatial_shape)
        if torch.unique(keys).numel() != keys.numel():
            raise ValueError("coords has duplicate voxels")

    @classmethod
    def _trusted(
        cls, features: Tensor, coords: Tensor, spatial_shape: Int3, batch_size: int, cache: Optional[Dict] = None
    ) -> "SparseVoxelTensor":
        """Builds without the coordinate checks, for sites an op produced itself."""
        out = cls.__new__(cls)
        out.features, out.coords, out.spatial_shape, out.batch_size = features, coords, spatial_shape, batch_size
        out.cache = {} if cache is None else cache
        return out

    def replace_features(self, features: Tensor) -> "SparseVoxelTensor":
        """Same sites (and cache), new (N, C') features: for norms and activations."""
        if features.dim() != 2 or features.shape[0] != self.coords.shape[0]:
            raise ValueError(f"features must be (N, C) with N = {self.coords.shape[0]}, got {tuple(features.shape)}")
        return SparseVoxelTensor._trusted(features, self.coords, self.spatial_shape, self.batch_size, self.cache)

    def to_dense(self) -> Tensor:
        """(B, C, X, Y, Z), zero at inactive voxels; differentiable in the features."""
        c = self.coords
        dense = self.features.new_zeros((self.batch_size,) + tuple(self.spatial_shape) + (self.features.shape[1],))
        dense = dense.index_put((c[:, 0], c[:, 1], c[:, 2], c[:, 3]), self.features)
        return dense.permute(0, 4, 1, 2, 3).contiguous()

    @staticmethod
    def from_dense(dense: Tensor, mask: Optional[Tensor] = None) -> "SparseVoxelTensor":
        """(B, C, X, Y, Z) -> the sites where ``mask`` (B, X, Y, Z) is true (default: any channel != 0)."""
        if dense.dim() != 5:
            raise ValueError(f"dense must be (B, C, X, Y, Z), got {tuple(dense.shape)}")
        if mask is None:
            mask = (dense != 0).any(dim=1)
        coords = torch.nonzero(mask)
        feats = dense.permute(0, 2, 3, 4, 1)[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]]
        return SparseVoxelTensor(feats, coords, tuple(dense.shape[2:]), int(dense.shape[0]))  # type: ignore[arg-type]


@dataclass(frozen=True)
class Rulebook:
    """Pairs per kernel offset: rows ``in_idx[ptr[j]:ptr[j+1]]`` feed ``out_idx[...]`` through ``W[j]``."""

    in_idx: Tensor  # (P,) int64
    out_idx: Tensor  # (P,) int64
    ptr: Tuple[int, ...]  # (K + 1,) python ints
    num_out: int


def kernel_offsets(kernel_size: IntOr3, device: torch.device = torch.device("cpu")) -> Tensor:
    """(K, 3) int64 kernel positions ``(ix, iy, iz)``, row-major: the order of the flattened weight."""
    k = _triple(kernel_size, "kernel_size")
    axes = [torch.arange(n, device=device) for n in k]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)


def conv_output_shape(
    spatial_shape: Sequence[int], kernel_size: IntOr3, stride: IntOr3 = 1, padding: IntOr3 = 0, dilation: IntOr3 = 1
) -> Int3:
    """``floor((n + 2p - d(k - 1) - 1) / s) + 1`` per axis, as ``torch.nn.Conv3d``."""
    k, s, p, d = (
        _triple(v, name)
        for v, name in ((kernel_size, "kernel_size"), (stride, "stride"), (padding, "padding"), (dilation, "dilation"))
    )
    out = tuple((n + 2 * p[a] - d[a] * (k[a] - 1) - 1) // s[a] + 1 for a, n in enumerate(spatial_shape))
    if min(out) < 1:
        raise ValueError(
            f"conv of {tuple(spatial_shape)} with kernel {k}, stride {s}, padding {p}, "
            f"dilation {d} has an empty output {out}"
        )
    return out  # type: ignore[return-value]


def submanifold_rulebook(x: SparseVoxelTensor, kernel_size: IntOr3 = 3, dilation: IntOr3 = 1) -> Rulebook:
    """Pairs of a submanifold conv on the sites of ``x`` (cached on ``x.cache``)."""
    k, d = _triple(kernel_size, "kernel_size"), _triple(dilation, "dilation")
    if any(n % 2 == 0 for n in k):
        raise ValueError(f"submanifold conv needs an odd kernel_size, got {k}")
    key = ("subm", k, d)
    if key not in x.cache:
        centre = torch.tensor([(n - 1) // 2 for n in k], device=x.coords.device)
        offs = (kernel_offsets(k, x.coords.device) - centre) * torch.tensor(d, device=x.coords.device)
        reach = int(offs.abs().max()) if offs.numel() else 0
        table = build_voxel_table(x.coords, x.spatial_shape, x.batch_size, halo=reach)
        found = lookup_neighbours(table, x.coords, offs).T  # (K, N): input row feeding output site n
        valid = found >= 0
        j, out_site = torch.nonzero(valid, as_tuple=True)
        counts = torch.bincount(j, minlength=valid.shape[0])
        ptr = (0,) + tuple(torch.cumsum(counts, 0).tolist())
        x.cache[key] = Rulebook(in_idx=found[j, out_site], out_idx=out_site, ptr=ptr, num_out=int(x.coords.shape[0]))
    return x.cache[key]


def strided_rulebook(
    x: SparseVoxelTensor, kernel_size: IntOr3 = 3, stride: IntOr3 = 1, padding: IntOr3 = 0, dilation: IntOr3 = 1
) -> Tuple[Rulebook, Tensor, Int3]:
    """Pairs, output coords (N_out, 4) and output shape of a regular sparse conv (cached on ``x.cache``)."""
    k, s, p, d = (
        _triple(v, name)
        for v, name in ((kernel_size, "kernel_size"), (stride, "stride"), (padding, "padding"), (dilation, "dilation"))
    )
    key = ("conv", k, s, p, d)
    if key not in x.cache:
        dev = x.coords.device
        out_shape = conv_output_shape(x.spatial_shape, k, s, p, d)
        # input q reaches output p through kernel index i (per axis) when p * s = q + pad - i * d;
        # the test separates by axis, so it is done on (k_a, N) per axis and combined once
        valid_axes, pos_axes = [], []
        for a in range(3):
            t = x.coords[None, :, a + 1] + p[a] - torch.arange(k[a], device=dev)[:, None] * d[a]
            pos_a = torch.div(t, s[a], rounding_mode="floor")
            valid_axes.append((t - pos_a * s[a] == 0) & (pos_a >= 0) & (pos_a < out_shape[a]))
            pos_axes.append(pos_a)
        valid = valid_axes[0][:, None, None] & valid_axes[1][None, :, None] & valid_axes[2][None, None, :]
        valid = valid.reshape(-1, x.coords.shape[0])  # (K, N), offsets row-major as the weight
        j, q = torch.nonzero(valid, as_tuple=True)  # grouped by offset, inputs ascending within
        jx, jy, jz = j // (k[1] * k[2]), (j // k[2]) % k[1], j % k[2]
        out_coords_all = torch.stack([x.coords[q, 0], pos_axes[0][jx, q], pos_axes[1][jy, q], pos_axes[2][jz, q]], 1)
        keys = linear_keys(out_coords_all, out_shape)
        uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
        X, Y, Z = out_shape
        out_coords = torch.stack([uniq // (X * Y * Z), (uniq // (Y * Z)) % X, (uniq // Z) % Y, uniq % Z], dim=1)
        counts = torch.bincount(j, minlength=valid.shape[0])
        ptr = (0,) + tuple(torch.cumsum(counts, 0).tolist())
        x.cache[key] = (Rulebook(in_idx=q, out_idx=inverse, ptr=ptr, num_out=int(uniq.numel())), out_coords, out_shape)
    return x.cache[key]


def _mm(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` with at least ``_MIN_GEMM_ROWS`` rows, so BLAS never splits the contraction."""
    rows = a.shape[0]
    if rows >= _MIN_GEMM_ROWS or a.is_cuda:
        return a @ b
    return (torch.cat([a, a.new_zeros(_MIN_GEMM_ROWS - rows, a.shape[1])]) @ b)[:rows]


def _atb(a: Tensor, b: Tensor) -> Tensor:
    """``a.T @ b`` (P, I) x (P, O) -> (I, O); fixed chunks and a fixed summation tree in deterministic mode."""
    if not torch.are_deterministic_algorithms_enabled() or a.is_cuda:
        return a.T @ b
    n_rows = a.shape[0]
    chunk = max(16, -(-n_rows // _ATB_CHUNKS))
    n = max(2, -(-n_rows // chunk))
    pad = n * chunk - n_rows
    if pad:
        a = torch.cat([a, a.new_zeros(pad, a.shape[1])])
        b = torch.cat([b, b.new_zeros(pad, b.shape[1])])
    part = torch.bmm(a.reshape(n, chunk, -1).transpose(1, 2), b.reshape(n, chunk, -1))
    while part.shape[0] > 1:
        if part.shape[0] % 2:
            part = torch.cat([part, torch.zeros_like(part[:1])])
        part = part[0::2] + part[1::2]
    return part[0]


def _add_rows(out: Tensor, idx: Tensor, values: Tensor) -> None:
    """``out[idx] += values`` for unique ``idx``; without CUDA atomics in deterministic mode."""
    if out.is_cuda and torch.are_deterministic_algorithms_enabled():
        out.index_put_((idx,), out.index_select(0, idx) + values)
    else:
        out.index_add_(0, idx, values)


class _RulebookConv(torch.autograd.Function):
    @staticmethod
    @without_autocast
    def forward(
        ctx, features: Tensor, weight: Tensor, in_idx: Tensor, out_idx: Tensor, ptr: Tuple[int, ...], num_out: int
    ) -> Tensor:
        dtype = common_dtype(features, weight)
        ctx.input_dtypes = (features.dtype, weight.dtype)
        features, weight = features.to(dtype), weight.to(dtype)
        out = features.new_zeros(num_out, weight.shape[2])
        for j in range(weight.shape[0]):
            lo, hi = ptr[j], ptr[j + 1]
            if hi > lo:
                _add_rows(out, out_idx[lo:hi], _mm(features.index_select(0, in_idx[lo:hi]), weight[j]))
        ctx.save_for_backward(features, weight, in_idx, out_idx)
        ctx.ptr = ptr
        return out

    @staticmethod
    @once_differentiable
    @without_autocast
    def backward(ctx, grad_out: Tensor):
        features, weight, in_idx, out_idx = ctx.saved_tensors
        need_f, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_f = torch.zeros_like(features) if need_f else None
        grad_w = torch.zeros_like(weight) if need_w else None
        grad_out = grad_out.to(features.dtype).contiguous()
        for j in range(weight.shape[0]):
            lo, hi = ctx.ptr[j], ctx.ptr[j + 1]
            if hi == lo:
                continue
            g = grad_out.index_select(0, out_idx[lo:hi])
            if grad_f is not None:
                _add_rows(grad_f, in_idx[lo:hi], _mm(g, weight[j].T))
            if grad_w is not None:
                grad_w[j] = _atb(features.index_select(0, in_idx[lo:hi]), g)
        f_dtype, w_dtype = ctx.input_dtypes
        grad_f = None if grad_f is None else grad_f.to(f_dtype)
        grad_w = None if grad_w is None else grad_w.to(w_dtype)
        return grad_f, grad_w, None, None, None, None


def rulebook_conv(features: Tensor, weight: Tensor, rulebook: Rulebook, bias: Optional[Tensor] = None) -> Tensor:
    """Gather -> matmul -> scatter. features (N_in, C_in), weight (K, C_in, C_out) -> (N_out, C_out)."""
    if weight.dim() != 3 or weight.shape[1] != features.shape[1] or weight.shape[0] != len(rulebook.ptr) - 1:
        raise ValueError(
            f"weight must be (K={len(rulebook.ptr) - 1}, C_in={features.shape[1]}, C_out), got {tuple(weight.shape)}"
        )
    out = _RulebookConv.apply(features, weight, rulebook.in_idx, rulebook.out_idx, rulebook.ptr, rulebook.num_out)
    return out if bias is None else out + bias


def _check_weight(x: SparseVoxelTensor, weight: Tensor) -> Int3:
    if weight.dim() != 5 or weight.shape[3] != x.features.shape[1]:
        raise ValueError(f"weight must be (kx, ky, kz, C_in={x.features.shape[1]}, C_out), got {tuple(weight.shape)}")
    return tuple(weight.shape[:3])  # type: ignore[return-value]


def submanifold_conv3d(
    x: SparseVoxelTensor, weight: Tensor, bias: Optional[Tensor] = None, dilation: IntOr3 = 1
) -> SparseVoxelTensor:
    """Submanifold conv: weight (kx, ky, kz, C_in, C_out), odd kernel; output on the sites of ``x``."""
    k = _check_weight(x, weight)
    rb = submanifold_rulebook(x, k, dilation)
    feats = rulebook_conv(x.features, weight.reshape(-1, weight.shape[3], weight.shape[4]), rb, bias)
    return x.replace_features(feats)


def sparse_conv3d(
    x: SparseVoxelTensor,
    weight: Tensor,
    bias: Optional[Tensor] = None,
    stride: IntOr3 = 1,
    padding: IntOr3 = 0,
    dilation: IntOr3 = 1,
) -> SparseVoxelTensor:
    """Regular sparse conv: weight (kx, ky, kz, C_in, C_out); output on every voxel an input reaches."""
    k = _check_weight(x, weight)
    rb, out_coords, out_shape = strided_rulebook(x, k, stride, padding, dilation)
    feats = rulebook_conv(x.features, weight.reshape(-1, weight.shape[3], weight.shape[4]), rb, bias)
    return SparseVoxelTensor._trusted(feats, out_coords, out_shape, x.batch_size)


_BACKENDS = ("torch", "spconv", "auto")


class _SparseConvBase(torch.nn.Module):
    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: IntOr3, bias: bool, backend: str = "torch"
    ) -> None:
        super().__init__()
        if backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
        self.backend = backend
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.kernel_size = _triple(kernel_size, "kernel_size")
        self.weight = torch.nn.Parameter(torch.empty(*self.kernel_size, self.in_channels, self.out_channels))
        self.bias = torch.nn.Parameter(torch.empty(self.out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # torch.nn.Conv3d's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias
        bound = 1.0 / (self.in_channels * self.kernel_size[0] * self.kernel_size[1] * self.kernel_size[2]) ** 0.5
        torch.nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            torch.nn.init.uniform_(self.bias, -bound, bound)

    def _use_spconv(self, x: SparseVoxelTensor) -> bool:
        if self.backend == "torch":
            return False
        if self.backend == "spconv":
            return True
        from tacocc.ops.spconv_backend import spconv_unavailable_reason

        return x.features.is_cuda and spconv_unavailable_reason() is None


class SubMConv3d(_SparseConvBase):
    """Submanifold sparse conv (output sites = input sites). ``weight``: (kx, ky, kz, C_in, C_out).

    ``backend``: ``"torch"`` (ours, default), ``"spconv"`` (CUDA tensors only, spconv installed), or
    ``"auto"`` (spconv when it can serve the input, else ours).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: IntOr3 = 3,
        dilation: IntOr3 = 1,
        bias: bool = True,
        backend: str = "torch",
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, bias, backend)
        self.dilation = _triple(dilation, "dilation")

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        if self._use_spconv(x):
            from tacocc.ops.spconv_backend import spconv_submanifold_conv3d

            return spconv_submanifold_conv3d(x, self.weight, self.bias, self.dilation)
        return submanifold_conv3d(x, self.weight, self.bias, self.dilation)


class SparseConv3d(_SparseConvBase):
    """Regular (strided) sparse conv (output sites = all voxels reached). ``weight``: (kx, ky, kz, C_in, C_out).

    ``backend`` as in :class:`SubMConv3d`.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: IntOr3 = 3,
        stride: IntOr3 = 1,
        padding: IntOr3 = 0,
        dilation: IntOr3 = 1,
        bias: bool = True,
        backend: str = "torch",
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, bias, backend)
        self.stride = _triple(stride, "stride")
        self.padding = _triple(padding, "padding")
        self.dilation = _triple(dilation, "dilation")

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        if self._use_spconv(x):
            from tacocc.ops.spconv_backend import spconv_sparse_conv3d

            return spconv_sparse_conv3d(x, self.weight, self.bias, self.stride, self.padding, self.dilation)
        return sparse_conv3d(x, self.weight, self.bias, self.stride, self.padding, self.dilation)
