"""Autocast and our custom autograd functions.

Under ``torch.autocast`` (bf16 on CUDA, the training default there), the ops inside a custom
``torch.autograd.Function`` are cast one by one: a matmul comes out in bf16 while the buffer it is added
to was made in float32, and ``index_add_`` refuses the pair (or, worse, a sum quietly runs in bf16). So
each of our functions (sparse conv, LSS pooling, the rasterizer's compositing) runs its forward and
backward bodies with autocast off and computes in the promoted dtype of its floating inputs
(:func:`common_dtype`): float32 parameters keep those operators in float32 under autocast, as gsplat
and spconv's float32 kernels are. Their outputs then enter the autocast region again like any
float32 tensor.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Callable, TypeVar

import torch
from torch import Tensor

F = TypeVar("F", bound=Callable)


def autocast_off(device: torch.device):
    """A context that turns autocast off on ``device``'s type (a no-op where autocast does not exist)."""
    kind = device.type
    available = getattr(torch.amp, "is_autocast_available", lambda t: t in ("cpu", "cuda"))
    if not available(kind):
        return contextlib.nullcontext()
    return torch.autocast(kind, enabled=False)


def without_autocast(fn: F) -> F:
    """Decorates ``forward`` / ``backward`` of a ``torch.autograd.Function``: the body runs with autocast
    off on the device of its first tensor argument."""

    @functools.wraps(fn)
    def wrapper(ctx, *args, **kwargs):
        device = next((a.device for a in args if isinstance(a, Tensor)), torch.device("cpu"))
        with autocast_off(device):
            return fn(ctx, *args, **kwargs)

    return wrapper  # type: ignore[return-value]


def common_dtype(*tensors: Tensor) -> torch.dtype:
    """The promoted dtype of the floating-point tensors given (ignoring the others)."""
    out = None
    for t in tensors:
        if isinstance(t, Tensor) and t.is_floating_point():
            out = t.dtype if out is None else torch.promote_types(out, t.dtype)
    return torch.float32 if out is None else out
