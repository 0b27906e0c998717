"""Exact k-nearest-neighbour retrieval between two sets of voxels on an integer grid.

The adaptive fuser (paper Sec. 3.1) looks up, for every non-empty voxel of one modality, its k nearest
non-empty voxels of the other. Both sets live on the same integer grid, so no ``N x M`` distance matrix
is needed: the target voxels are indexed by position (:mod:`tacocc.ops.voxel_hash`) and each query
probes the grid in shells of growing radius around itself.

Exactness. Round ``r`` probes every offset with squared length ``d2`` in ``((r-1)^2, r^2]`` (round 1
also probes ``d2 = 0``), so after round ``r`` every target within ``d2 <= r^2`` has been seen. A query is
final once it holds ``k`` candidates after a round: anything it has not seen is farther than ``r^2``,
hence farther than every candidate it keeps. Because shells grow in distance, a round only appends to
a query's list (the first ``k - found`` new hits in key order). When a query would probe more offsets
than its sample has target voxels (very sparse targets, or fewer than ``k`` of them), it is answered by
a direct scan of its sample's targets instead, which is exact and then the cheaper of the two.

Far queries. Queries still unfinished after a few rounds (typically empty space far from the targets)
get a lower bound ``d1`` on the squared distance to their nearest target, from a distance transform of
the target occupancy on coarse cells (separable min-plus passes, Saito-Toriwaki), and skip every shell
with ``r^2 < d1``, which cannot contain a target. This is a pure speed-up; the rounds it skips are empty
by construction.

Tie-breaking. Neighbours are ordered by squared distance, then by the target's row index. Both parts go
into one int64 key (``d2 * M + row``), so the order is total and the result equals a brute-force
``(d2, row)`` sort exactly.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
from torch import Tensor

from tacocc.ops.voxel_hash import build_voxel_table, check_coords, lookup_neighbours

_SENTINEL = torch.iinfo(torch.int64).max
_CHUNK_ELEMENTS = 1 << 20  # candidates (queries x offsets, or queries x targets) held at once
_HALO = 16  # dense tables: shells up to this radius are looked up without bounds checks
_SORTED_LOOKUP_COST = 8  # a binary-search probe costs about as much as scanning this many targets
_SCAN_COST = 0.5  # scanning one target costs about this many dense-table probes (measured, 1 thread)
_EDT_AFTER_ROUND = 3  # queries still open at this round get a distance-bound start radius
_EDT_PAYOFF = 8  # compute the bound when open queries x ball size x this exceeds its cost
_EDT_CELL = 4  # the bound is a distance transform on cells of this many voxels a side


def shell_offsets(radius: int, spatial_shape: Sequence[int], device: torch.device) -> Tuple[Tensor, Tensor]:
    """Integer offsets with squared length in ``((radius-1)^2, radius^2]`` (``[0, 1]`` for radius 1).

    Offsets that cannot stay inside a grid of ``spatial_shape`` (``|d_axis| >= size``) are left out.
    Returns ``(offsets (S, 3) int64, d2 (S,) int64)``.
    """
    axes = [torch.arange(-min(radius, n - 1), min(radius, n - 1) + 1, device=device) for n in spatial_shape]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
    d2 = (grid * grid).sum(dim=1)
    lo = -1 if radius == 1 else (radius - 1) ** 2
    keep = (d2 > lo) & (d2 <= radius * radius)
    return grid[keep], d2[keep]


def _min_plus_transform(f: Tensor, costs: Sequence[Tensor]) -> Tensor:
    """``g(p) = min_q f(q) + sum_a cost_a[p_a, q_a]`` for f (B, X, Y, Z), one (L_a, L_a) cost per axis.

    Separable because the cost is a sum over axes: one 1D min-plus pass per axis (Saito-Toriwaki).
    With ``cost_a[i, j] = (i - j)^2`` and ``f`` = 0 on occupied voxels, ``big`` elsewhere, this is the
    exact squared Euclidean distance transform.
    """
    for axis, cost in zip((1, 2, 3), costs):
        moved = f.movedim(axis, -1)
        length = moved.shape[-1]
        lines = moved.reshape(-1, length)
        out = torch.empty_like(lines)
        step = max(1, _CHUNK_ELEMENTS // (length * length))
        for s in range(0, lines.shape[0], step):
            out[s : s + step] = (lines[s : s + step, None, :] + cost[None]).amin(dim=-1)
        f = out.reshape(moved.shape).movedim(-1, axis)
    return f


def _distance_lower_bound(occupied: Tensor, factor: int = _EDT_CELL) -> Tensor:
    """A lower bound on the squared distance to the nearest occupied voxel, (B, X, Y, Z) int64.

    Computed on cells of ``factor``^3 voxels: between a voxel and any voxel of a cell ``c`` cells away
    along an axis (``c >= 1``) lie at least ``factor * (c - 1) + 1`` voxels, so the squared distance is at
    least the sum over axes of the squares of those gaps. The cell-level transform is ``factor``^3 times
    smaller than the exact one; the bound only decides where a query's shell search starts.
    """
    b, X, Y, Z = occupied.shape
    pad = [(-n) % factor for n in (X, Y, Z)]
    occ = torch.nn.functional.pad(occupied.float(), (0, pad[2], 0, pad[1], 0, pad[0]))
    cells = torch.nn.functional.max_pool3d(occ[:, None], factor)[:, 0] > 0
    big = sum((s - 1) ** 2 for s in (X, Y, Z)) + 1
    costs = []
    for n in cells.shape[1:]:
        pos = torch.arange(n, device=occupied.device)
        gap = (factor * ((pos[:, None] - pos[None]).abs() - 1) + 1).clamp(min=0)
        costs.append(gap * gap)
    bound = _min_plus_transform(torch.where(cells, 0, big).long(), costs)
    return bound.repeat_interleave(factor, 1).repeat_interleave(factor, 2).repeat_interleave(factor, 3)[:, :X, :Y, :Z]


def _ceil_sqrt(v: Tensor) -> Tensor:
    """Exact ``ceil(sqrt(v))`` for non-negative int64 ``v`` (float sqrt, then integer correction)."""
    r = torch.sqrt(v.double()).floor().long()
    r = torch.where(r * r > v, r - 1, r)
    r = torch.where((r + 1) * (r + 1) <= v, r + 1, r)
    return torch.where(r * r < v, r + 1, r)


def _scan(query: Tensor, target: Tensor, rows: Tensor, q_sel: Tensor, k: int, scale: int, best: Tensor) -> None:
    """Direct scan: writes into ``best[q_sel]`` the ``k`` smallest keys over ``target[rows]``.

    The squared distances come from one matrix product, ``|q|^2 + |t|^2 - 2 q.t``, in float64, and the
    keys ``d2 * scale + row`` stay in float64 too: every value is an integer below 2^53 (checked by the
    caller), so both are exact, and a (queries, targets) block takes four passes instead of the dozen an
    int64 difference-and-sum needs."""
    kk = min(k, int(rows.numel()))
    if kk == 0 or q_sel.numel() == 0:
        return
    t = target[rows, 1:].double()
    t_sq = (t * t).sum(1)
    row_f = rows.double()
    t_T = t.T.contiguous()
    step = max(1, _CHUNK_ELEMENTS // max(1, int(rows.numel())))
    for s in range(0, int(q_sel.numel()), step):
        qs = q_sel[s : s + step]
        q = query[qs, 1:].double()
        keys = torch.mm(q, t_T).mul_(-2.0).add_(t_sq).add_((q * q).sum(1, keepdim=True))
        keys.mul_(float(scale)).add_(row_f)
        best[qs, :kk] = torch.topk(keys, kk, dim=1, largest=False, sorted=True).values.long()


def _append_hits(rows: Tensor, d2: Tensor, qa: Tensor, k: int, scale: int, best: Tensor, found: Tensor) -> None:
    """Appends each query's nearest new hits of one shell to ``best`` (all farther than what it holds).

    rows: (A, S) target rows or -1 for the queries ``qa`` (A,) and the shell's offsets with ``d2`` (S,).
    """
    qi, si = torch.nonzero(rows >= 0, as_tuple=True)
    if qi.numel() == 0:
        return
    key = d2[si] * scale + rows[qi, si]
    order = torch.sort(key, stable=True).indices
    order = order[torch.sort(qi[order], stable=True).indices]  # by query, then key
    qi, key = qi[order], key[order]
    counts = torch.bincount(qi, minlength=int(qa.numel()))
    starts = torch.cumsum(counts, 0) - counts
    have = found[qa]
    col = have[qi] + torch.arange(qi.numel(), device=qi.device) - starts[qi]
    keep = col < k
    best[qa[qi[keep]], col[keep]] = key[keep]
    found[qa] = torch.clamp(have + counts, max=k)


def knn_voxels(
    query: Tensor,
    target: Tensor,
    k: int,
    grid_shape: Sequence[int],
    batch_size: Optional[int] = None,
    method: str = "auto",
) -> Tuple[Tensor, Tensor]:
    """The ``k`` nearest target voxels of every query voxel, within the same sample.

    Args:
        query: (N, 4) integer ``(batch, x, y, z)``; may repeat voxels.
        target: (M, 4) integer ``(batch, x, y, z)``; voxels must be unique.
        k: neighbours per query (>= 0).
        grid_shape: (X, Y, Z); every coordinate must lie in ``[0, X) x [0, Y) x [0, Z)``.
        batch_size: number of samples; default ``max batch index + 1``.
        method: lookup table layout, ``"auto"``, ``"dense"`` or ``"sorted"`` (see ``voxel_hash``).

    Returns:
        idx: (N, k) int64 rows of ``target``, nearest first (ties: lower row first), ``-1`` padding
            where the query's sample has fewer than ``k`` targets.
        dist2: (N, k) float32 squared Euclidean distance in voxels, ``inf`` padding.
    """
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    shape = check_coords(query, grid_shape, "query", batch_size)
    check_coords(target, grid_shape, "target", batch_size)
    if query.device != target.device:
        raise ValueError(f"query is on {query.device} but target on {target.device}")
    device = query.device
    n, m = int(query.shape[0]), int(target.shape[0])
    idx = torch.full((n, k), -1, dtype=torch.long, device=device)
    dist2 = torch.full((n, k), float("inf"), dtype=torch.float32, device=device)
    if n == 0 or m == 0 or k == 0:
        return idx, dist2

    b = batch_size if batch_size is not None else int(max(query[:, 0].max(), target[:, 0].max())) + 1
    max_d2 = sum((s - 1) ** 2 for s in shape)
    scale = m  # key = d2 * M + row, row < M
    if (max_d2 + 1) * scale >= 2**53:  # the direct scan forms the keys in float64
        raise ValueError(f"grid {shape} with {m} targets overflows the exact (d2, row) key (2^53)")
    query = query.long()
    table = build_voxel_table(target, shape, b, method, halo=_HALO)
    tb = target[:, 0].long()
    q_count = torch.bincount(tb, minlength=b)[query[:, 0]]
    best = torch.full((n, k), _SENTINEL, dtype=torch.long, device=device)
    found = torch.zeros(n, dtype=torch.long, device=device)
    start = torch.ones(n, dtype=torch.long, device=device)  # first shell worth probing

    all_q = torch.arange(n, device=device)
    active = all_q[q_count > k]
    scan = [all_q[q_count <= k]]
    ball = [0]  # ball[r]: offsets with d2 <= r^2 (clipped to the grid)
    radius = 0
    grid_cost = b * shape[0] * shape[1] * shape[2] * sum(shape) // _EDT_CELL**4
    lookup_cost = 1 if table.method == "dense" else _SORTED_LOOKUP_COST  # per probe, in scanned targets
    while active.numel():
        radius += 1
        off, d2 = shell_offsets(radius, shape, device)
        ball.append(ball[-1] + int(off.shape[0]))
        if radius == _EDT_AFTER_ROUND and active.numel() * ball[-1] * _EDT_PAYOFF > grid_cost:
            occupied = torch.zeros((b,) + shape, dtype=torch.bool, device=device)
            occupied[tb, target[:, 1].long(), target[:, 2].long(), target[:, 3].long()] = True
            d1 = _distance_lower_bound(occupied)[query[active, 0], query[active, 1], query[active, 2], query[active, 3]]
            start[active] = torch.clamp(_ceil_sqrt(d1), min=radius)
        # Probing further costs more than reading the whole sample: scan it directly instead.
        ball_t = torch.tensor(ball, device=device)
        probed = ball_t[-1] - ball_t[torch.clamp(start[active] - 1, max=radius)]
        costly = q_count[active] * _SCAN_COST < probed * lookup_cost
        if bool(costly.any()):
            scan.append(active[costly])
            active = active[~costly]
        probing = active[start[active] <= radius]
        if off.shape[0] and probing.numel():
            step = max(1, _CHUNK_ELEMENTS // int(off.shape[0]))
            for s in range(0, int(probing.numel()), step):
                qa = probing[s : s + step]
                _append_hits(lookup_neighbours(table, query[qa], off), d2, qa, k, scale, best, found)
        active = active[found[active] < k]

    scan_q = torch.cat(scan)
    if scan_q.numel():
        qb = query[scan_q, 0]
        for sample in torch.unique(qb).tolist():
            rows = torch.nonzero(tb == sample).squeeze(1)
            _scan(query, target, rows, scan_q[qb == sample], k, scale, best)

    valid = best != _SENTINEL
    idx = torch.where(valid, best % scale, idx)
    dist2 = torch.where(valid, (best // scale).to(torch.float32), dist2)
    return idx, dist2
