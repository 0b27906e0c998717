"""The cascaded head: label-grid logits, refinement where the coarse stage (or the labels) say occupied, bounded in
training; the helpers it is built from."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from tacocc.model.head import (
    CascadedOccupancyHead,
    HeadConfig,
    coarse_targets,
    downsample_labels,
    fine_children,
    labels_at,
    nearest_index,
    pointwise_at_active,
    refine_parents,
)


def _head(label_shape=(8, 8, 4), ratio=2):
    torch.manual_seed(0)
    return CascadedOccupancyHead(
        HeadConfig(in_channels=6, channels=16, blocks=1, cascade_ratio=ratio, label_shape=label_shape)
    )


def test_logits_on_the_label_grid_and_gradients():
    head = _head().eval()
    x = torch.randn(2, 6, 4, 4, 2, requires_grad=True)
    out = head(x)
    assert out.logits.shape == (2, 17, 8, 8, 4) and out.coarse_logits.shape == (2, 17, 4, 4, 2)
    out.logits.sum().backward()
    assert x.grad.abs().sum() > 0


def test_fine_grid_is_resampled_when_it_is_not_the_label_grid():
    head = _head(label_shape=(10, 10, 4)).eval()
    out = head(torch.randn(1, 6, 4, 4, 2))
    assert out.logits.shape == (1, 17, 10, 10, 4) and out.refined.shape == (1, 8, 8, 4)


def _all_empty(head):
    with torch.no_grad():
        head.coarse.bias[:] = torch.tensor([50.0] + [0.0] * 16)  # the coarse stage says: all empty


def test_training_refines_the_children_of_every_occupied_label_voxel_s_parent():
    head = _head().train()
    labels = torch.zeros(1, 8, 8, 4, dtype=torch.long)
    labels[0, 1, 2, 3] = 4
    labels[0, 7, 7, 0] = 255  # ignore is not occupied
    _all_empty(head)
    out = head(torch.randn(1, 6, 4, 4, 2), labels)
    assert out.logits is None  # training builds no dense grid unless asked
    # the parent of (1, 2, 3) is coarse (0, 1, 1); its 8 children are fine (0..1, 2..3, 2..3)
    expected = torch.zeros(1, 8, 8, 4, dtype=torch.bool)
    expected[0, 0:2, 2:4, 2:4] = True
    assert torch.equal(out.refined, expected)
    assert out.fine_logits.shape == (8, 17) and out.fine_index.tolist()[0] == [0, 0, 2, 2]


def test_refined_voxels_differ_from_the_upsampled_coarse_logits_only_there():
    head = _head().train()
    x = torch.randn(1, 6, 4, 4, 2)
    _all_empty(head)
    plain = head(x, dense=True).logits
    up = F.interpolate(head(x).coarse_logits, size=(8, 8, 4), mode="trilinear", align_corners=False)
    assert torch.allclose(plain, up)  # nothing predicted occupied, no labels: nothing refined
    labels = torch.zeros(1, 8, 8, 4, dtype=torch.long)
    labels[0, 0, 0, 0] = 3
    out = head(x, labels, dense=True)
    diff = (plain - out.logits).abs().sum(1)[0] > 1e-6
    assert torch.equal(diff, out.refined[0]) and int(diff.sum()) == 8
    # the dense grid holds the fine logits at the refined voxels
    f = out.fine_index
    assert torch.allclose(out.logits[f[:, 0], :, f[:, 1], f[:, 2], f[:, 3]], out.fine_logits)


def test_training_refines_at_most_max_refine_coarse_voxels_per_sample_and_inference_all():
    torch.manual_seed(0)
    head = CascadedOccupancyHead(HeadConfig(in_channels=6, channels=16, blocks=1, label_shape=(8, 8, 4), max_refine=5))
    with torch.no_grad():
        head.coarse.bias[:] = torch.tensor([-50.0] + [0.0] * 16)  # untrained-like: everything "occupied"
    x = torch.randn(2, 6, 4, 4, 2)
    out = head.train()(x)
    assert out.fine_index.shape[0] == 2 * 5 * 8  # 5 parents of 32 per sample, 8 children each
    assert torch.equal(torch.bincount(out.fine_index[:, 0]), torch.tensor([40, 40]))
    assert head.eval()(x).fine_index.shape[0] == 2 * 32 * 8


def test_refine_parents_draws_without_replacement_per_sample_in_order():
    cand = torch.zeros(3, 4, 4, 2, dtype=torch.bool)
    cand[0] = True  # 32 candidates
    cand[1, 0, 0, 0] = cand[1, 3, 3, 1] = True  # 2 candidates, fewer than the cap: all kept
    g = torch.Generator().manual_seed(1)
    parents = refine_parents(cand, 6, g)
    assert torch.bincount(parents[:, 0], minlength=3).tolist() == [6, 2, 0]
    keys = ((parents[:, 0] * 4 + parents[:, 1]) * 4 + parents[:, 2]) * 2 + parents[:, 3]
    assert torch.equal(keys, keys.unique())  # distinct and sorted
    assert bool(cand[parents[:, 0], parents[:, 1], parents[:, 2], parents[:, 3]].all())
    assert parents[6:].tolist() == [[1, 0, 0, 0], [1, 3, 3, 1]]
    assert torch.equal(refine_parents(cand), torch.nonzero(cand))  # no cap: every candidate


def test_fine_children_counted_by_hand():
    kids = fine_children(torch.tensor([[1, 2, 0, 3]]), 2)
    assert kids.tolist() == [[1, 4 + a, 0 + b, 6 + c] for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    assert fine_children(torch.tensor([[0, 1, 1, 1]]), 3).shape == (27, 4)


def test_labels_at_reads_the_label_voxel_holding_each_fine_centre():
    labels = torch.arange(5 * 3 * 2).reshape(1, 5, 3, 2)
    fine_shape = (8, 4, 2)  # not the label grid: 8 fine voxels over 5 label voxels along x
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in fine_shape], indexing="ij"), -1).reshape(-1, 3)
    fine_index = torch.cat([torch.zeros(len(idx), 1, dtype=torch.long), idx], 1)
    got = labels_at(labels, fine_index, fine_shape)
    ref = F.interpolate(labels[:, None].float(), size=fine_shape, mode="nearest-exact")[0, 0].long()
    assert torch.equal(got, ref[idx[:, 0], idx[:, 1], idx[:, 2]])
    # by hand, x only: fine centre (i + 0.5) * 5 / 8 -> label voxel 0, 0, 1, 2, 2, 3, 4, 4
    assert [int(nearest_index(torch.tensor([[i, 0, 0]]), fine_shape, (5, 3, 2))[0, 0]) for i in range(8)] == [
        0,
        0,
        1,
        2,
        2,
        3,
        4,
        4,
    ]


def test_coarse_targets_of_a_label_grid_that_is_not_the_fine_grid():
    labels = torch.zeros(1, 5, 4, 2, dtype=torch.long)
    labels[0, 4, 0, 0] = 7  # read by fine x 6 and 7 (centres 6.5 * 5/8 = 4.06, 7.5 * 5/8 = 4.69), coarse x 3
    out = coarse_targets(labels, (4, 2, 1), 2, num_classes=17)
    assert out.shape == (1, 4, 2, 1) and out[0, 3, 0, 0] == 7 and int((out != 0).sum()) == 1


def test_pointwise_at_active_equals_the_dense_1x1_convolution():
    torch.manual_seed(0)
    active = torch.rand(2, 5, 4, 3, generator=torch.Generator().manual_seed(1)) < 0.3
    # a fused volume: features at some voxels, computed from upstream parameters; constant zeros elsewhere
    upstream = torch.randn(2, 6, 5, 4, 3, dtype=torch.float64, requires_grad=True)
    v = upstream * active[:, None]
    w = torch.randn(4, 6, 1, 1, 1, dtype=torch.float64, requires_grad=True)
    got = pointwise_at_active(v, w, active)
    ref = F.conv3d(v, w)
    assert torch.allclose(got, ref, atol=1e-12)
    assert torch.allclose(pointwise_at_active(v, w), ref, atol=1e-12)  # active found from the values
    g = torch.randn_like(ref)
    gu, gw = torch.autograd.grad(got, (upstream, w), g, retain_graph=True)
    ru, rw = torch.autograd.grad(ref, (upstream, w), g)
    assert torch.allclose(gu, ru, atol=1e-12) and torch.allclose(gw, rw, atol=1e-12)


def test_downsample_labels_nearest():
    labels = torch.arange(16).reshape(1, 4, 4, 1)
    assert torch.equal(
        downsample_labels(labels, (2, 2, 1), num_classes=17)[0, :, :, 0], torch.tensor([[0, 2], [8, 10]])
    )


def test_sample_fine_equals_full_trilinear_upsampling():
    import torch.nn.functional as F

    from tacocc.model.head import sample_fine

    torch.manual_seed(0)
    vol = torch.randn(2, 3, 4, 5, 3, dtype=torch.float64)
    fine = (8, 10, 6)
    full = F.interpolate(vol, size=fine, mode="trilinear", align_corners=False)
    idx = torch.stack([torch.randint(0, n, (40,)) for n in fine], 1)
    b = torch.randint(0, 2, (40,))
    got = sample_fine(vol, b, idx, fine)
    assert torch.allclose(got, full[b, :, idx[:, 0], idx[:, 1], idx[:, 2]], atol=1e-12)


def test_downsample_labels_keeps_every_occupied_block():
    # one (4, 2, 2) volume into (2, 1, 1) blocks of 2 x 2 x 2, counted by hand
    labels = torch.zeros(1, 4, 2, 2, dtype=torch.long)
    labels[0, 0, 0, 0] = 9  # block 0: one road voxel among seven empty ones -> road (nearest would say empty)
    labels[0, 2:, :, :] = 255  # block 1: all ignore -> 255
    out = downsample_labels(labels, (2, 1, 1), "occupied", num_classes=20)
    assert out[0, :, 0, 0].tolist() == [9, 255]
    assert downsample_labels(labels, (2, 1, 1), num_classes=17)[0, 0, 0, 0].item() in (0, 9)
    # majority among the occupied voxels, the lowest class on a tie; ignore and empty do not vote
    labels = torch.tensor([[1, 1, 4, 4], [4, 255, 0, 0]]).reshape(1, 2, 2, 2)
    assert downsample_labels(labels, (1, 1, 1), "occupied", num_classes=17)[0, 0, 0, 0].item() == 4
    labels = torch.tensor([[1, 1, 4, 4], [255, 255, 0, 0]]).reshape(1, 2, 2, 2)
    assert downsample_labels(labels, (1, 1, 1), "occupied", num_classes=17)[0, 0, 0, 0].item() == 1
    with pytest.raises(ValueError, match="coarse label rule"):
        downsample_labels(labels, (1, 1, 1), "mode", num_classes=17)
