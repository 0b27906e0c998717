"""The optional spconv backend: refused with a reason where it cannot run; equal to ours where it can."""

from __future__ import annotations

import pytest
import torch

from tacocc.ops.sparse_conv import SparseConv3d, SparseVoxelTensor, SubMConv3d
from tacocc.ops.spconv_backend import spconv_unavailable_reason


def _sparse(device, seed=0):
    gen = torch.Generator().manual_seed(seed)
    mask = torch.rand(2, 20, 18, 8, generator=gen) < 0.2
    coords = torch.nonzero(mask)
    feats = torch.randn(coords.shape[0], 8, generator=gen)
    return SparseVoxelTensor(feats.to(device), coords.to(device), (20, 18, 8), 2)


def test_cpu_tensors_are_refused_with_a_reason():
    conv = SubMConv3d(8, 4, backend="spconv")
    with pytest.raises(RuntimeError, match="spconv backend needs"):
        conv(_sparse("cpu"))
    auto = SubMConv3d(8, 4, backend="auto")
    assert auto(_sparse("cpu")).features.shape[1] == 4  # 'auto' falls back to ours on the CPU
    with pytest.raises(ValueError, match="backend"):
        SubMConv3d(8, 4, backend="mink")


@pytest.mark.skipif(
    spconv_unavailable_reason() is not None, reason=f"needs spconv and a CUDA device: {spconv_unavailable_reason()}"
)
@pytest.mark.parametrize(
    "make", [lambda b: SubMConv3d(8, 4, 3, backend=b), lambda b: SparseConv3d(8, 4, 3, stride=2, padding=1, backend=b)]
)
def test_spconv_equals_ours_on_cuda(make):
    torch.manual_seed(0)
    ours, theirs = make("torch").cuda(), make("spconv").cuda()
    theirs.load_state_dict(ours.state_dict())
    x = _sparse("cuda")
    outs = []
    for conv in (ours, theirs):
        conv.zero_grad()
        y = conv(x)
        (y.features**2).sum().backward()
        outs.append((y.coords, y.features.detach(), conv.weight.grad.clone()))
    assert torch.equal(outs[0][0], outs[1][0])
    torch.testing.assert_close(outs[0][1], outs[1][1], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(outs[0][2], outs[1][2], rtol=1e-3, atol=1e-3)
