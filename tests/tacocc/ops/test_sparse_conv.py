"""Sparse conv against dense torch.nn.functional.conv3d on the same active sites."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from tacocc.ops.sparse_conv import (
    SparseConv3d,
    SparseVoxelTensor,
    SubMConv3d,
    conv_output_shape,
    sparse_conv3d,
    submanifold_conv3d,
)


def random_sparse(seed: int, shape=(7, 6, 5), batch=2, channels=3, density=0.3, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    mask = torch.rand((batch,) + shape, generator=gen) < density
    coords = torch.nonzero(mask)
    coords = coords[torch.randperm(coords.shape[0], generator=gen)]  # rows in no particular order
    feats = torch.randn(coords.shape[0], channels, generator=gen, dtype=dtype)
    return SparseVoxelTensor(feats, coords, shape, batch)


def dense_input(x: SparseVoxelTensor) -> torch.Tensor:
    """Densify with an explicit loop (independent of to_dense); inactive voxels are zero."""
    dense = torch.zeros((x.batch_size, x.features.shape[1]) + tuple(x.spatial_shape), dtype=x.features.dtype)
    for row, (b, i, j, k) in enumerate(x.coords.tolist()):
        dense[b, :, i, j, k] = x.features[row].detach()
    return dense.requires_grad_(True)


def at_sites(dense: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    return dense.permute(0, 2, 3, 4, 1)[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]]


def compare(x, weight, bias, sparse_fn, dense_kwargs, out_sites_from_dense):
    """Forward and backward (features, weight, bias) of the sparse op against dense conv3d."""
    feats = x.features.detach().clone().requires_grad_(True)
    w = weight.detach().clone().requires_grad_(True)
    b = bias.detach().clone().requires_grad_(True)
    y = sparse_fn(x.replace_features(feats), w, b)
    dense_in = dense_input(x)
    wd = weight.detach().clone().requires_grad_(True)
    bd = bias.detach().clone().requires_grad_(True)
    dense_out = F.conv3d(dense_in, wd.permute(4, 3, 0, 1, 2), bd, **dense_kwargs)
    if out_sites_from_dense:
        # output sites: every voxel of the dense output that an active input voxel reaches
        occ = (dense_input(x).detach().abs().sum(1, keepdim=True) > 0).to(weight.dtype)
        ones = torch.ones((1, 1) + tuple(weight.shape[:3]), dtype=weight.dtype)
        reached = F.conv3d(occ, ones, **dense_kwargs)[:, 0] > 0
        expect = torch.nonzero(reached)
        assert torch.equal(y.coords, expect)  # same sites, sorted by (b, x, y, z)
        assert tuple(y.spatial_shape) == tuple(dense_out.shape[2:])
    else:
        assert torch.equal(y.coords, x.coords)
    ref = at_sites(dense_out, y.coords)
    torch.testing.assert_close(y.features, ref, rtol=1e-10, atol=1e-10)
    r = torch.randn(ref.shape, generator=torch.Generator().manual_seed(5), dtype=ref.dtype)
    (y.features * r).sum().backward()
    (ref * r).sum().backward()
    torch.testing.assert_close(feats.grad, at_sites(dense_in.grad, x.coords), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(w.grad, wd.grad, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(b.grad, bd.grad, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("kernel,dilation", [((3, 3, 3), (1, 1, 1)), ((3, 5, 1), (1, 1, 1)), ((3, 3, 3), (2, 1, 2))])
def test_submanifold_equals_masked_dense_conv(seed, kernel, dilation):
    x = random_sparse(seed)
    gen = torch.Generator().manual_seed(seed + 10)
    weight = torch.randn(*kernel, 3, 4, generator=gen, dtype=torch.float64)
    bias = torch.randn(4, generator=gen, dtype=torch.float64)
    pad = tuple((k - 1) // 2 * d for k, d in zip(kernel, dilation))
    compare(
        x,
        weight,
        bias,
        lambda t, w, b: submanifold_conv3d(t, w, b, dilation),
        dict(padding=pad, dilation=dilation),
        out_sites_from_dense=False,
    )


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize(
    "kernel,stride,padding,dilation",
    [
        (3, 2, 1, 1),
        (2, 2, 0, 1),
        (3, 1, 0, 1),
        ((3, 3, 1), (2, 2, 1), (1, 1, 0), 1),
        (3, 1, 2, 2),
        ((1, 3, 3), (1, 2, 3), (0, 1, 1), 1),
    ],
)
def test_strided_equals_dense_conv_on_output_sites(seed, kernel, stride, padding, dilation):
    x = random_sparse(seed, density=0.15)
    k = (kernel,) * 3 if isinstance(kernel, int) else kernel
    gen = torch.Generator().manual_seed(seed + 20)
    weight = torch.randn(*k, 3, 2, generator=gen, dtype=torch.float64)
    bias = torch.randn(2, generator=gen, dtype=torch.float64)
    compare(
        x,
        weight,
        bias,
        lambda t, w, b: sparse_conv3d(t, w, b, stride, padding, dilation),
        dict(stride=stride, padding=padding, dilation=dilation),
        out_sites_from_dense=True,
    )


def _run(x, conv, threads):
    torch.set_num_threads(threads)
    feats = x.features.detach().clone().requires_grad_(True)
    y = conv(x.replace_features(feats))
    r = torch.randn(y.features.shape, generator=torch.Generator().manual_seed(3))
    grads = torch.autograd.grad((y.features * r).sum(), [feats, conv.weight])
    return y.features.detach(), grads[0], grads[1]


@pytest.mark.parametrize("make", [lambda: SubMConv3d(16, 32, 3), lambda: SparseConv3d(16, 32, 3, stride=2, padding=1)])
def test_thread_count_does_not_change_results(make):
    torch.manual_seed(0)
    x = random_sparse(4, shape=(40, 40, 8), batch=2, channels=16, density=0.2, dtype=torch.float32)
    conv = make()
    before = torch.get_num_threads()
    try:
        one, two = _run(x, conv, 1), _run(x, conv, 2)
        assert torch.equal(one[0], two[0])  # forward: bitwise
        assert torch.equal(one[1], two[1])  # input gradient: bitwise
        torch.testing.assert_close(one[2], two[2], rtol=1e-5, atol=1e-4)  # BLAS-split reduction, as conv3d
        torch.use_deterministic_algorithms(True)
        one_d, two_d = _run(x, conv, 1), _run(x, conv, 2)
        for a, b in zip(one_d, two_d):
            assert torch.equal(a, b)
        torch.testing.assert_close(one_d[2], one[2], rtol=1e-5, atol=1e-4)
    finally:
        torch.use_deterministic_algorithms(False)
        torch.set_num_threads(before)


def test_gradcheck_float64():
    x = random_sparse(2, shape=(4, 4, 3), batch=1, channels=2, density=0.4)
    gen = torch.Generator().manual_seed(1)
    w_s = torch.randn(3, 3, 3, 2, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    w_c = torch.randn(2, 2, 2, 2, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    f = x.features.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, w: submanifold_conv3d(x.replace_features(a), w).features, (f, w_s))
    assert torch.autograd.gradcheck(lambda a, w: sparse_conv3d(x.replace_features(a), w, stride=2).features, (f, w_c))


def test_modules_layout_cache_and_chaining():
    x = random_sparse(3, shape=(8, 8, 4), channels=3, dtype=torch.float32)
    subm, down = SubMConv3d(3, 8, 3), SparseConv3d(8, 16, 3, stride=2, padding=1, bias=False)
    assert subm.weight.shape == (3, 3, 3, 3, 8) and down.weight.shape == (3, 3, 3, 8, 16) and down.bias is None
    y = subm(x)
    assert y.features.shape == (x.features.shape[0], 8) and y.cache is x.cache  # same sites, shared rulebooks
    z = down(y.replace_features(torch.relu(y.features)))
    assert tuple(z.spatial_shape) == conv_output_shape((8, 8, 4), 3, 2, 1) == (4, 4, 2)
    assert z.to_dense().shape == (2, 16, 4, 4, 2)
    rb = x.cache[("subm", (3, 3, 3), (1, 1, 1))]
    subm(x)
    assert x.cache[("subm", (3, 3, 3), (1, 1, 1))] is rb


def test_to_dense_from_dense_roundtrip():
    x = random_sparse(6, channels=2)
    dense = x.to_dense()
    torch.testing.assert_close(dense, dense_input(x).detach())
    back = SparseVoxelTensor.from_dense(dense, mask=(dense_input(x).detach() != 0).any(1))
    order = torch.argsort(((x.coords[:, 0] * 7 + x.coords[:, 1]) * 6 + x.coords[:, 2]) * 5 + x.coords[:, 3])
    assert torch.equal(back.coords, x.coords[order])
    assert torch.equal(back.features, x.features[order])


def test_bad_input_is_rejected():
    x = random_sparse(0)
    with pytest.raises(ValueError, match="odd"):
        submanifold_conv3d(x, torch.zeros(2, 3, 3, 3, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="C_in=3"):
        sparse_conv3d(x, torch.zeros(3, 3, 3, 4, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="duplicate"):
        c = torch.tensor([[0, 1, 1, 1], [0, 1, 1, 1]])
        submanifold_conv3d(SparseVoxelTensor(torch.ones(2, 1), c, (3, 3, 3), 1), torch.zeros(3, 3, 3, 1, 1))
    with pytest.raises(ValueError, match="coords"):
        SparseVoxelTensor(torch.ones(1, 1), torch.tensor([[0, 3, 0, 0]]), (3, 3, 3), 1)
    with pytest.raises(ValueError, match="features"):
        SparseVoxelTensor(torch.ones(2, 1), torch.tensor([[0, 1, 0, 0]]), (3, 3, 3), 1)
