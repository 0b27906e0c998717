"""knn_voxels against a brute-force torch.cdist reference (exact, including the tie order)."""

from __future__ import annotations

import math

import pytest
import torch

from tacocc.ops.knn import knn_voxels, shell_offsets


def reference_knn(query: torch.Tensor, target: torch.Tensor, k: int):
    """Full distance matrix; ties broken by a stable sort over target rows (lower row first)."""
    n, m = query.shape[0], target.shape[0]
    idx = torch.full((n, k), -1, dtype=torch.long)
    d2 = torch.full((n, k), float("inf"))
    if n == 0 or m == 0:
        return idx, d2
    dist = torch.cdist(query[:, 1:].double(), target[:, 1:].double(), compute_mode="donot_use_mm_for_euclid_dist")
    dist = (dist * dist).round()
    dist[query[:, None, 0] != target[None, :, 0]] = float("inf")
    sorted_d2, order = torch.sort(dist, dim=1, stable=True)
    kk = min(k, m)
    found = torch.isfinite(sorted_d2[:, :kk])
    idx[:, :kk] = torch.where(found, order[:, :kk], -1)
    d2[:, :kk] = sorted_d2[:, :kk].float()
    return idx, d2


def random_voxels(gen: torch.Generator, count: int, batches: int, shape) -> torch.Tensor:
    """``count`` distinct voxels spread over ``batches`` samples of a grid."""
    total = batches * shape[0] * shape[1] * shape[2]
    flat = torch.randperm(total, generator=gen)[:count]
    z = flat % shape[2]
    y = (flat // shape[2]) % shape[1]
    x = (flat // (shape[2] * shape[1])) % shape[0]
    b = flat // (shape[2] * shape[1] * shape[0])
    return torch.stack([b, x, y, z], dim=1)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("method", ["dense", "sorted"])
def test_matches_bruteforce_random(seed, method):
    gen = torch.Generator().manual_seed(seed)
    shape = (14, 11, 5)
    for n_q, n_t, k in [(200, 150, 4), (80, 500, 7), (300, 12, 3), (50, 3, 5)]:
        query = random_voxels(gen, n_q, 3, shape)
        # queries may repeat and may sit on target voxels
        query = torch.cat([query, query[:10]])
        target = random_voxels(gen, n_t, 3, shape)
        idx, d2 = knn_voxels(query, target, k, shape, batch_size=3, method=method)
        ref_idx, ref_d2 = reference_knn(query, target, k)
        assert torch.equal(idx, ref_idx), (n_q, n_t, k)
        assert torch.equal(d2, ref_d2)


def test_sparse_targets_in_large_grid():
    """Few targets far apart: queries need many shells or the direct scan; both must stay exact."""
    gen = torch.Generator().manual_seed(7)
    shape = (64, 48, 8)
    query = random_voxels(gen, 400, 2, shape)
    for n_t in (40, 300, 2000):
        target = random_voxels(gen, n_t, 2, shape)
        for k in (1, 4):
            idx, d2 = knn_voxels(query, target, k, shape, batch_size=2)
            ref_idx, ref_d2 = reference_knn(query, target, k)
            assert torch.equal(idx, ref_idx)
            assert torch.equal(d2, ref_d2)


def test_ties_ordered_by_target_row():
    # six face neighbours at distance 1, listed in a scrambled order, plus a far one at row 0
    q = torch.tensor([[0, 5, 5, 5]])
    t = torch.tensor([[0, 9, 9, 9], [0, 5, 5, 6], [0, 4, 5, 5], [0, 5, 6, 5], [0, 6, 5, 5], [0, 5, 4, 5], [0, 5, 5, 4]])
    idx, d2 = knn_voxels(q, t, 4, (10, 10, 10))
    assert idx.tolist() == [[1, 2, 3, 4]]
    assert d2.tolist() == [[1.0, 1.0, 1.0, 1.0]]
    idx, d2 = knn_voxels(q, t, 7, (10, 10, 10))
    assert idx.tolist() == [[1, 2, 3, 4, 5, 6, 0]]
    assert d2[0, -1].item() == 48.0


def test_batches_are_separate():
    q = torch.tensor([[0, 1, 1, 1], [1, 1, 1, 1], [2, 0, 0, 0]])
    t = torch.tensor([[1, 1, 1, 2], [0, 7, 7, 7], [1, 1, 1, 1]])
    idx, d2 = knn_voxels(q, t, 2, (8, 8, 8), batch_size=3)
    assert idx.tolist() == [[1, -1], [2, 0], [-1, -1]]
    assert d2.tolist() == [[108.0, float("inf")], [0.0, 1.0], [float("inf"), float("inf")]]


def test_empty_sets_and_k_edge_cases():
    shape = (4, 4, 4)
    q = torch.tensor([[0, 1, 2, 3], [0, 0, 0, 0]])
    t = torch.tensor([[0, 3, 3, 3]])
    empty = torch.zeros((0, 4), dtype=torch.long)
    idx, d2 = knn_voxels(q, empty, 3, shape)
    assert idx.tolist() == [[-1] * 3] * 2 and bool(torch.isinf(d2).all())
    idx, d2 = knn_voxels(empty, t, 3, shape)
    assert idx.shape == (0, 3) and d2.shape == (0, 3)
    idx, d2 = knn_voxels(q, t, 3, shape)  # k > |target|
    assert idx.tolist() == [[0, -1, -1], [0, -1, -1]]
    assert d2[:, 0].tolist() == [5.0, 27.0]
    idx, d2 = knn_voxels(q, t, 0, shape)
    assert idx.shape == (2, 0)


def test_bad_input_is_rejected():
    shape = (4, 4, 4)
    q = torch.tensor([[0, 1, 1, 1]])
    with pytest.raises(ValueError, match="duplicate"):
        knn_voxels(q, torch.tensor([[0, 1, 1, 1], [0, 1, 1, 1]]), 1, shape)
    with pytest.raises(ValueError, match="query"):
        knn_voxels(torch.tensor([[0, 4, 0, 0]]), q, 1, shape)
    with pytest.raises(ValueError, match="target"):
        knn_voxels(q, torch.tensor([[0, 0, -1, 0]]), 1, shape)
    with pytest.raises(ValueError, match="integers"):
        knn_voxels(q.float(), q, 1, shape)


def test_shell_offsets_partition_the_ball():
    shape = (9, 9, 3)
    seen = []
    for r in range(1, 6):
        off, d2 = shell_offsets(r, shape, torch.device("cpu"))
        assert torch.equal(d2, (off * off).sum(1))
        assert bool((d2 <= r * r).all()) and (r == 1 or bool((d2 > (r - 1) ** 2).all()))
        seen.append(off)
    seen = torch.cat(seen)
    assert torch.unique(seen, dim=0).shape[0] == seen.shape[0]  # disjoint shells
    axes = [torch.arange(-min(5, n - 1), min(5, n - 1) + 1) for n in shape]
    cube = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    assert seen.shape[0] == int(((cube * cube).sum(1) <= 25).sum())  # and together they fill the ball


def test_distance_transform_start_keeps_results_exact(monkeypatch):
    """Force the far-query shortcut (EDT start radius) on a case with many far queries."""
    import tacocc.ops.knn as knn

    gen = torch.Generator().manual_seed(11)
    shape = (40, 36, 6)
    query = random_voxels(gen, 600, 2, shape)
    # targets in two small clusters per sample, so most queries are far from all of them
    blob = torch.stack(torch.meshgrid(torch.arange(8), torch.arange(8), torch.arange(5), indexing="ij"), -1).reshape(
        -1, 3
    )
    parts = [
        torch.cat([torch.full((blob.shape[0], 1), b), blob + torch.tensor(c)], 1)
        for b in (0, 1)
        for c in ((2, 3, 0), (28, 24, 1))
    ]
    target = torch.cat(parts)
    calls = []
    real_bound = knn._distance_lower_bound
    monkeypatch.setattr(knn, "_distance_lower_bound", lambda occ: calls.append(1) or real_bound(occ))
    monkeypatch.setattr(knn, "_EDT_PAYOFF", 10**9)
    idx, d2 = knn_voxels(query, target, 4, shape, batch_size=2)
    assert calls, "the distance transform was not used"
    ref_idx, ref_d2 = reference_knn(query, target, 4)
    assert torch.equal(idx, ref_idx) and torch.equal(d2, ref_d2)


def test_distance_transforms_and_ceil_sqrt():
    from tacocc.ops.knn import _ceil_sqrt, _distance_lower_bound, _min_plus_transform

    gen = torch.Generator().manual_seed(12)
    shape = (13, 7, 6)
    occ = torch.rand((2,) + shape, generator=gen) < 0.03
    occ[1] = False
    occ[1, 12, 6, 5] = True
    cells = torch.stack(torch.meshgrid(*[torch.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    exact = torch.stack(
        [((cells[:, None] - torch.nonzero(occ[b])[None]) ** 2).sum(-1).amin(1).reshape(shape) for b in range(2)]
    )
    sq = [(torch.arange(n)[:, None] - torch.arange(n)[None]) ** 2 for n in shape]
    assert torch.equal(_min_plus_transform(torch.where(occ, 0, 10**6).long(), sq), exact)
    bound = _distance_lower_bound(occ)
    assert bool((bound <= exact).all()) and bool((bound[occ] == 0).all())
    assert bound.float().mean() > 0.3 * exact.float().mean()  # a bound worth having, not just zeros
    v = torch.arange(0, 2000)
    assert torch.equal(_ceil_sqrt(v), torch.tensor([math.isqrt(x - 1) + 1 if x else 0 for x in v.tolist()]))


@pytest.mark.parametrize("scan_cost", [0.0, 1e9])
def test_direct_scan_and_shell_search_each_exact_on_the_fuser_s_case(monkeypatch, scan_cost):
    """Queries spread over a 100 x 100 x 8 volume, targets on a few surfaces (the fuser's image -> lidar
    case), with ties everywhere: answered by shells only (scan cost 1e9) or by the direct scan as soon as
    it pays (0), both equal the brute force, tie order included."""
    import tacocc.ops.knn as knn

    monkeypatch.setattr(knn, "_SCAN_COST", scan_cost)
    gen = torch.Generator().manual_seed(3)
    shape = (100, 100, 8)
    query = random_voxels(gen, 1500, 2, shape)
    ground = torch.stack(torch.meshgrid(torch.arange(0, 100, 7), torch.arange(0, 100, 5), indexing="ij"), -1).reshape(
        -1, 2
    )
    target = torch.cat(
        [torch.cat([torch.full((len(ground), 1), b), ground, torch.full((len(ground), 1), 1)], 1) for b in (0, 1)]
    )
    target = torch.cat([target, random_voxels(gen, 40, 2, shape)]).unique(dim=0)
    target = target[torch.randperm(len(target), generator=gen)]  # rows not in key order
    idx, d2 = knn_voxels(query, target, 4, shape, batch_size=2)
    ref_idx, ref_d2 = reference_knn(query, target, 4)
    assert torch.equal(idx, ref_idx) and torch.equal(d2, ref_d2)
