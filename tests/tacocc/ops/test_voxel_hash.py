"""Voxel lookup tables (dense with and without halo, sorted keys) against a python dict."""

from __future__ import annotations

import pytest
import torch

from tacocc.ops.voxel_hash import build_voxel_table, lookup_neighbours, lookup_voxels


@pytest.mark.parametrize("method,halo", [("dense", 0), ("dense", 2), ("sorted", 0)])
def test_lookups_match_a_dict(method, halo):
    gen = torch.Generator().manual_seed(0)
    shape = (6, 5, 4)
    flat = torch.randperm(2 * 6 * 5 * 4, generator=gen)[:70]
    coords = torch.stack([flat // 120, (flat // 20) % 6, (flat // 4) % 5, flat % 4], 1)
    where = {tuple(c): i for i, c in enumerate(coords.tolist())}
    table = build_voxel_table(coords, shape, batch_size=2, method=method, halo=halo)
    assert table.method == method
    probe = torch.stack(
        [torch.randint(-1, 3, (300,), generator=gen)]
        + [torch.randint(-2, n + 2, (300,), generator=gen) for n in shape],
        1,
    )
    expect = [where.get(tuple(p), -1) for p in probe.tolist()]
    assert lookup_voxels(table, probe).tolist() == expect
    inside = coords[:25]
    for reach in (1, 3):  # within and beyond the halo
        axes = [torch.arange(-reach, reach + 1)] * 3
        offsets = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        got = lookup_neighbours(table, inside, offsets)
        want = [
            [where.get((c[0], c[1] + o[0], c[2] + o[1], c[3] + o[2]), -1) for o in offsets.tolist()]
            for c in inside.tolist()
        ]
        assert got.tolist() == want


def test_duplicates_and_bad_method_are_rejected():
    c = torch.tensor([[0, 1, 1, 1], [0, 2, 2, 2], [0, 1, 1, 1]])
    with pytest.raises(ValueError, match="duplicate"):
        build_voxel_table(c, (3, 3, 3))
    with pytest.raises(ValueError, match="method"):
        build_voxel_table(c[:2], (3, 3, 3), method="hash")
    empty = build_voxel_table(torch.zeros((0, 4), dtype=torch.long), (3, 3, 3))
    assert lookup_voxels(empty, c).tolist() == [-1, -1, -1]
