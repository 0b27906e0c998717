"""The cascaded head: label-grid logits, refinement where the coarse stage (or the labels) say occupied."""

from __future__ import annotations

import pytest
import torch

from tacocc.model.head import CascadedOccupancyHead, HeadConfig, downsample_labels


def _head(label_shape=(8, 8, 4), ratio=2):
    torch.manual_seed(0)
    return CascadedOccupancyHead(HeadConfig(in_channels=6, channels=16, blocks=1, cascade_ratio=ratio, label_shape=label_shape))


def test_logits_on_the_label_grid_and_gradients():
    head = _head()
    x = torch.randn(2, 6, 4, 4, 2, requires_grad=True)
    out = head(x)
    assert out.logits.shape == (2, 17, 8, 8, 4) and out.coarse_logits.shape == (2, 17, 4, 4, 2)
    out.logits.sum().backward()
    assert x.grad.abs().sum() > 0


def test_fine_grid_is_resampled_when_it_is_not_the_label_grid():
    head = _head(label_shape=(10, 10, 4))
    out = head(torch.randn(1, 6, 4, 4, 2))
    assert out.logits.shape == (1, 17, 10, 10, 4) and out.refined.shape == (1, 8, 8, 4)


def test_training_refines_every_occupied_label_voxel():
    head = _head()
    labels = torch.zeros(1, 8, 8, 4, dtype=torch.long)
    labels[0, 1, 2, 3] = 4
    labels[0, 7, 7, 0] = 255  # ignore is not occupied
    with torch.no_grad():
        head.coarse.bias[:] = torch.tensor([50.0] + [0.0] * 16)  # the coarse stage says: all empty
    out = head(torch.randn(1, 6, 4, 4, 2), labels)
    assert out.refined.sum() == 1 and out.refined[0, 1, 2, 3]


def test_refined_voxels_differ_from_the_upsampled_coarse_logits_only_there():
    head = _head()
    x = torch.randn(1, 6, 4, 4, 2)
    with torch.no_grad():
        head.coarse.bias[:] = torch.tensor([50.0] + [0.0] * 16)
    plain = head(x).logits
    labels = torch.zeros(1, 8, 8, 4, dtype=torch.long)
    labels[0, 0, 0, 0] = 3
    refined = head(x, labels).logits
    diff = (plain - refined).abs().sum(1)[0] > 1e-6
    assert diff.sum() == 1 and diff[0, 0, 0]


def test_downsample_labels_nearest():
    labels = torch.arange(16).reshape(1, 4, 4, 1)
    assert torch.equal(downsample_labels(labels, (2, 2, 1))[0, :, :, 0], torch.tensor([[0, 2], [8, 10]]))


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
    assert downsample_labels(labels, (2, 1, 1))[0, 0, 0, 0].item() in (0, 9)
    # majority among the occupied voxels, the lowest class on a tie; ignore and empty do not vote
    labels = torch.tensor([[1, 1, 4, 4], [4, 255, 0, 0]]).reshape(1, 2, 2, 2)
    assert downsample_labels(labels, (1, 1, 1), "occupied")[0, 0, 0, 0].item() == 4
    labels = torch.tensor([[1, 1, 4, 4], [255, 255, 0, 0]]).reshape(1, 2, 2, 2)
    assert downsample_labels(labels, (1, 1, 1), "occupied")[0, 0, 0, 0].item() == 1
    with pytest.raises(ValueError, match="coarse label rule"):
        downsample_labels(labels, (1, 1, 1), "mode")
