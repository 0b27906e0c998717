"""The adaptive fuser: bidirectional kNN weighting on a tiny volume, checked by hand and by reference."""

from __future__ import annotations

import pytest
import torch

from tacocc.model.fuser import AdaptiveFuser, FuserConfig, gather_neighbours


def _volumes(seed=0, B=2, C=4, shape=(6, 5, 3), p_img=0.5, p_lid=0.2):
    g = torch.Generator().manual_seed(seed)
    occ_i = torch.rand(B, *shape, generator=g) < p_img
    occ_l = torch.rand(B, *shape, generator=g) < p_lid
    img = torch.randn(B, C, *shape, generator=g) * occ_i[:, None]
    lid = torch.randn(B, C, *shape, generator=g) * occ_l[:, None]
    return img, occ_i, lid, occ_l


def test_gather_neighbours_pads_with_zeros():
    feats = torch.arange(6.0).reshape(3, 2)
    out = gather_neighbours(feats, torch.tensor([[2, -1], [0, 1]]))
    assert torch.equal(out, torch.tensor([[[4.0, 5.0], [0.0, 0.0]], [[0.0, 1.0], [2.0, 3.0]]]))


def test_none_mode_concatenates():
    img, oi, lid, ol = _volumes()
    out = AdaptiveFuser(FuserConfig(channels=4, mode="none"))(img, oi, lid, ol)
    assert torch.equal(out.features, torch.cat([img, lid], 1)) and out.k_image is None


def test_fixed_k_matches_a_brute_force_reference():
    torch.manual_seed(0)
    img, oi, lid, ol = _volumes()
    fuser = AdaptiveFuser(FuserConfig(channels=4, mode="fixed", fixed_k=2))
    out = fuser(img, oi, lid, ol)
    assert out.features.shape == (2, 16, 6, 5, 3)
    # reference for the image -> lidar direction: for every image query, its 2 nearest lidar voxels of the
    # same sample by (squared distance, row order), keys stacked, Linear, sigmoid, times the query
    ci = torch.nonzero(oi)
    cl = torch.nonzero(ol)
    fl = lid.permute(0, 2, 3, 4, 1)[ol]
    for n in range(0, len(ci), 7):
        b, x, y, z = ci[n].tolist()
        same = torch.nonzero(cl[:, 0] == b)[:, 0]
        d2 = ((cl[same, 1:] - ci[n, 1:]) ** 2).sum(1)
        order = sorted(range(len(same)), key=lambda i: (int(d2[i]), int(same[i])))[:2]
        keys = torch.zeros(2, 4)
        for slot, i in enumerate(order):
            keys[slot] = fl[same[i]]
        w = torch.sigmoid(fuser.weight_image(keys.flatten()[None]))[0]
        assert torch.allclose(out.features[b, 8:12, x, y, z], img[b, :, x, y, z] * w, atol=1e-6)
    # non-query voxels carry no weighted features
    assert torch.all(out.features[:, 8:12][~oi[:, None].expand(-1, 4, -1, -1, -1)] == 0)


def test_dynamic_mode_reports_k_and_backpropagates_to_both_selectors():
    torch.manual_seed(0)
    img, oi, lid, ol = _volumes()
    img.requires_grad_(True)
    fuser = AdaptiveFuser(FuserConfig(channels=4, mode="dynamic")).train()
    out = fuser(img, oi, lid, ol)
    assert out.k_image.shape == (int(oi.sum()),) and out.k_lidar.shape == (int(ol.sum()),)
    assert set(out.k_image.tolist()) <= {1.0, 2.0, 3.0, 4.0}
    out.features.square().sum().backward()
    assert fuser.k_image.mlp[0].weight.grad.abs().sum() > 0
    assert fuser.k_lidar.mlp[0].weight.grad.abs().sum() > 0
    assert img.grad.abs().sum() > 0


def test_empty_other_modality_gives_zero_keys():
    img, oi, lid, ol = _volumes()
    ol[:] = False
    lid[:] = 0
    fuser = AdaptiveFuser(FuserConfig(channels=4, mode="fixed", fixed_k=3))
    out = fuser(img, oi, lid, ol)
    # no keys: omega = sigmoid(bias) for every image query
    w = torch.sigmoid(fuser.weight_image.bias)
    b, x, y, z = torch.nonzero(oi)[0].tolist()
    assert torch.allclose(out.features[b, 8:12, x, y, z], img[b, :, x, y, z] * w)


def test_shape_mismatch_is_an_error():
    img, oi, lid, ol = _volumes()
    with pytest.raises(ValueError, match="one shape"):
        AdaptiveFuser(FuserConfig(channels=4))(img, oi, lid[:, :, :-1], ol[:, :-1])


@pytest.mark.parametrize("mode", ["none", "fixed", "dynamic"])
def test_pointwise_from_the_parts_equals_the_convolution_of_the_dense_volume(mode):
    """The head's first layer reads the fused volume from its parts: the same values, and the same gradients
    for the volumes upstream and for the fuser's parameters, as a 1x1x1 convolution of the dense concat."""
    torch.manual_seed(0)
    img, oi, lid, ol = _volumes(C=4)
    # the volumes depend on something upstream at their non-empty voxels only, as the branches' outputs do
    up_img, up_lid = img.double().requires_grad_(True), lid.double().requires_grad_(True)
    img, lid = up_img * oi[:, None], up_lid * ol[:, None]
    fuser = AdaptiveFuser(FuserConfig(channels=4, mode=mode, fixed_k=2)).double()
    w = torch.randn(5, fuser.cfg.out_channels, 1, 1, 1, dtype=torch.float64, requires_grad=True)
    g = torch.randn(2, 5, 6, 5, 3, dtype=torch.float64)
    params = [up_img, up_lid, w] + list(fuser.parameters())
    torch.manual_seed(1)  # the same Gumbel noise in both passes
    got = fuser(img, oi, lid, ol).pointwise(w)
    grads = torch.autograd.grad((got * g).sum(), params, allow_unused=True, retain_graph=True)
    torch.manual_seed(1)
    ref = torch.nn.functional.conv3d(fuser(img, oi, lid, ol).features, w)
    ref_grads = torch.autograd.grad((ref * g).sum(), params, allow_unused=True)
    # voxels where both modalities are (both rows land on one voxel), and where neither is
    assert bool((oi & ol).any()) and bool((~oi & ~ol).any())
    assert torch.allclose(got, ref, atol=1e-12)
    for a, b in zip(grads, ref_grads):
        assert (a is None and b is None) or torch.allclose(a, b, atol=1e-12)
