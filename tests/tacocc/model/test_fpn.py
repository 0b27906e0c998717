"""FPN neck: shapes, and the top-down merge worked out by hand."""

from __future__ import annotations

import pytest
import torch

from tacocc.model.fpn import FPN, top_down_merge


def test_top_down_merge_by_hand():
    fine = torch.zeros(1, 1, 2, 2)
    mid = torch.tensor([[[[1.0]]]])
    coarse = torch.tensor([[[[10.0]]]])
    out = top_down_merge([fine, mid, coarse])
    assert out[2].item() == 10.0 and out[1].item() == 11.0
    assert torch.equal(out[0], torch.full((1, 1, 2, 2), 11.0))
    # odd sizes: a 3x3 map takes the nearest coarse cell of a 2x2 one
    c = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]])
    merged = top_down_merge([torch.zeros(1, 1, 3, 3), c])[0]
    assert merged[0, 0].tolist() == [[1.0, 1.0, 2.0], [1.0, 1.0, 2.0], [3.0, 3.0, 4.0]]


def test_fpn_shapes_and_top_down_path():
    torch.manual_seed(0)
    fpn = FPN([256, 512, 1024, 2048], 64)
    feats = [torch.randn(2, c, s, s + 1) for c, s in zip((256, 512, 1024, 2048), (16, 8, 4, 2))]
    outs = fpn(feats)
    assert [tuple(o.shape) for o in outs] == [(2, 64, 16, 17), (2, 64, 8, 9), (2, 64, 4, 5), (2, 64, 2, 3)]
    changed = list(feats)
    changed[3] = feats[3] + 1.0
    assert not torch.allclose(fpn(changed)[0], outs[0])  # the coarsest level reaches the finest output
    with pytest.raises(ValueError, match="level 1"):
        fpn([feats[0], feats[0], feats[2], feats[3]])
