"""Exact k-nearest-neighbour retrieval between two sets of voxels on an integer grid.

The adaptive fuser (paper Sec. 3.1) looks up, for every non-empty voxel of one modality, its k nearest
non-empty voxels of the other. Both sets live on the same integer grid, so no ``N x M`` distance matrix
is needed: the target voxels are indexed by position (:mod:`tacocc.ops.voxel_hash`) and each query
probes the grid in shells of growing radius around itself.

Exactness. Round ``r`` probes every offset with squared length ``d2`` in ``((r-1)^2, r^2]`` (round 1
also probes ``d2 = 0``), so after round ``r`` every target within ``d2 <= r^2`` has been seen. A query is
final once it holds ``k`` candidates after a round: anything it has not seen is farther than ``r^2``,
hence farther than every candidate it keeps. When a query would probe more offsets than its sample has
target voxels (very sparse targets, or fewer than ``k`` of them), it is answered by a direct scan of its
sample's targets instead, which is exact and then the cheaper of the two.

Tie-breaking. Neighbours are ordered by squared distance, then by the target's row index. Both parts go
into one int64 key (``d2 * M + row``), so the order is total and the result equals a brute-force
``(d2, row)`` sort exactly.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
from torch import Tensor

from tacocc.ops.voxel_hash import build_voxel_table, check_coords, lookup_voxels

_SENTINEL = torch.iinfo(torch.int64).max
_CHUNK_ELEMENTS = 1 << 20  # candidates (queries x offsets, or queries x targets) held at once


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


def _scan(query: Tensor, target: Tensor, rows: Tensor, q_sel: Tensor, k: int, scale: int,
          best: Tensor) -> None:
    """Direct scan: writes into ``best[q_sel]`` the ``k`` smallest keys over ``target[rows]``."""
    kk = min(k, int(rows.numel()))
    if kk == 0 or q_sel.numel() == 0:
        return
    t = target[rows, 1:].long()
    step = max(1, _CHUNK_ELEMENTS // max(1, int(rows.numel())))
    for s in range(0, int(q_sel.numel()), step):
        qs = q_sel[s:s + step]
        diff = query[qs, None, 1:].long() - t[None]
        keys = (diff * diff).sum(dim=-1) * scale + rows[None]
        best[qs, :kk] = torch.topk(keys, kk, dim=1, largest=False, sorted=True).values


def knn_voxels(query: Tensor, target: Tensor, k: int, grid_shape: Sequence[int],
               batch_size: Optional[int] = None, method: str = "auto") -> Tuple[Tensor, Tensor]:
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
    if (max_d2 + 1) * scale >= _SENTINEL:
        raise ValueError(f"grid {shape} with {m} targets overflows the int64 (d2, row) key")
    table = build_voxel_table(target, shape, b, method)
    tb = target[:, 0].long()
    per_sample = torch.bincount(tb, minlength=b)
    q_count = per_sample[query[:, 0].long()]
    best = torch.full((n, k), _SENTINEL, dtype=torch.long, device=device)

    all_q = torch.arange(n, device=device)
    active = all_q[q_count > k]
    scan = [all_q[q_count <= k]]
    radius, probed = 0, 0
    while active.numel():
        radius += 1
        off, d2 = shell_offsets(radius, shape, device)
        probed += int(off.shape[0])
        # Probing further costs more than reading the whole sample: scan it directly instead.
        costly = q_count[active] < probed
        if bool(costly.any()):
            scan.append(active[costly])
            active = active[~costly]
        if off.shape[0] == 0 or active.numel() == 0:
            continue
        off4 = torch.cat([torch.zeros_like(off[:, :1]), off], dim=1)
        step = max(1, _CHUNK_ELEMENTS // int(off.shape[0]))
        for s in range(0, int(active.numel()), step):
            qa = active[s:s + step]
            rows = lookup_voxels(table, query[qa, None, :].long() + off4[None])
            keys = torch.where(rows >= 0, d2[None] * scale + rows, torch.full_like(rows, _SENTINEL))
            merged = torch.cat([best[qa], keys], dim=1)
            best[qa] = torch.topk(merged, k, dim=1, largest=False, sorted=True).values
        active = active[best[active, k - 1] == _SENTINEL]

    scan_q = torch.cat(scan)
    if scan_q.numel():
        qb = query[scan_q, 0].long()
        for sample in torch.unique(qb).tolist():
            rows = torch.nonzero(tb == sample).squeeze(1)
            _scan(query, target, rows, scan_q[qb == sample], k, scale, best)

    valid = best != _SENTINEL
    idx = torch.where(valid, best % scale, idx)
    dist2 = torch.where(valid, (best // scale).to(torch.float32), dist2)
    return idx, dist2

