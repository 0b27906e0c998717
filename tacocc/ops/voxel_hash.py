"""A lookup table from integer voxel coordinates ``(batch, x, y, z)`` to row indices.

The kNN search and the sparse convolution rulebooks both ask "which row, if any, sits at this voxel?"
for many voxels at once. Two layouts answer it, both exact and device-agnostic:

- ``dense``: a flat ``int32`` volume of ``B * X * Y * Z`` entries holding the row or ``-1``; a lookup is
  one gather. Used when the volume is small next to the number of rows (the paper's 128 x 128 x 16 grid
  is 262k entries per sample). An optional ``halo`` of ``-1`` cells around each sample lets neighbour
  lookups with offsets up to the halo skip the bounds checks (one add and one gather per pair).
- ``sorted``: the rows' linear keys, sorted; a lookup is a binary search (``torch.searchsorted``).
  Memory is O(rows) whatever the grid.

A voxel's linear key is ``((b * X + x) * Y + y) * Z + z``, so sorting by key orders voxels by batch, then
x, y, z.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import torch
from torch import Tensor

Shape3 = Tuple[int, int, int]

# Above this many entries (and above 32 entries per row) the dense volume gives way to sorted keys.
_DENSE_MIN_BUDGET = 1 << 23


def check_coords(
    coords: Tensor, spatial_shape: Sequence[int], name: str = "coords", batch_size: Optional[int] = None
) -> Shape3:
    """Checks that ``coords`` is an integer ``(N, 4)`` tensor ``(batch, x, y, z)`` inside the grid.

    Returns the grid shape as a tuple of 3 ints. Raises ``ValueError`` naming ``name`` otherwise.
    """
    shape = tuple(int(s) for s in spatial_shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"spatial_shape must be 3 positive ints, got {tuple(spatial_shape)}")
    if coords.dim() != 2 or coords.shape[1] != 4:
        raise ValueError(f"{name} must have shape (N, 4) [batch, x, y, z], got {tuple(coords.shape)}")
    if coords.dtype.is_floating_point or coords.dtype.is_complex or coords.dtype == torch.bool:
        raise ValueError(f"{name} must hold integers, got {coords.dtype}")
    if coords.numel():
        lo = coords.amin(dim=0)  # amin, not min(dim=0): the latter is ~1000x slower on small tensors here
        hi = coords.amax(dim=0)
        if bool((lo < 0).any()):
            raise ValueError(f"{name} has negative entries (min per column {lo.tolist()})")
        limit = torch.tensor(
            (batch_size if batch_size is not None else hi[0].item() + 1,) + shape, device=coords.device
        )
        if bool((hi >= limit).any()):
            raise ValueError(f"{name} reaches {hi.tolist()}, outside batch_size x spatial_shape {limit.tolist()}")
    return shape  # type: ignore[return-value]


def linear_keys(coords: Tensor, spatial_shape: Sequence[int]) -> Tensor:
    """(N, 4) ``(b, x, y, z)`` -> (N,) int64 keys ``((b * X + x) * Y + y) * Z + z``; no bounds check."""
    c = coords.long()
    X, Y, Z = (int(s) for s in spatial_shape)
    return ((c[:, 0] * X + c[:, 1]) * Y + c[:, 2]) * Z + c[:, 3]


@dataclass(frozen=True)
class VoxelTable:
    """Rows of a coordinate set, addressable by voxel. Build it with :func:`build_voxel_table`."""

    spatial_shape: Shape3
    batch_size: int
    num_rows: int
    method: str  # "dense" or "sorted"
    halo: int = 0  # dense: -1 cells padded on every side of every sample
    volume: Optional[Tensor] = None  # dense: (B*(X+2h)*(Y+2h)*(Z+2h),) int32, row or -1
    sorted_keys: Optional[Tensor] = None  # sorted: (M,) int64 ascending
    sorted_rows: Optional[Tensor] = None  # sorted: (M,) int64, the row of each sorted key


def _padded_keys(coords: Tensor, table: VoxelTable) -> Tensor:
    """(N, 4) in-grid coords -> (N,) int64 index into the dense (padded) volume."""
    h = table.halo
    X, Y, Z = (s + 2 * h for s in table.spatial_shape)
    c = coords.long()
    return ((c[:, 0] * X + c[:, 1] + h) * Y + c[:, 2] + h) * Z + c[:, 3] + h


def build_voxel_table(
    coords: Tensor, spatial_shape: Sequence[int], batch_size: Optional[int] = None, method: str = "auto", halo: int = 0
) -> VoxelTable:
    """Indexes the rows of ``coords`` (M, 4) ``(b, x, y, z)`` by voxel.

    ``batch_size`` defaults to ``max(b) + 1``. ``method`` is ``"dense"``, ``"sorted"`` or ``"auto"``
    (dense when ``B*X*Y*Z <= max(2**23, 32 * M)``); ``halo`` pads a dense volume (see module doc).
    Coordinates must be unique: a duplicate raises
    ``ValueError``, because a voxel can then not name a single row.
    """
    shape = check_coords(coords, spatial_shape, "coords", batch_size)
    m = int(coords.shape[0])
    b = int(batch_size) if batch_size is not None else (int(coords[:, 0].max()) + 1 if m else 1)
    X, Y, Z = shape
    total = b * X * Y * Z
    if method == "auto":
        method = "dense" if total <= max(_DENSE_MIN_BUDGET, 32 * m) else "sorted"
    if method not in ("dense", "sorted"):
        raise ValueError(f"method must be 'auto', 'dense' or 'sorted', got {method!r}")
    keys = linear_keys(coords, shape)
    sorted_keys, order = torch.sort(keys, stable=True)
    if m > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
        first = int(order[1:][sorted_keys[1:] == sorted_keys[:-1]][0])
        raise ValueError(f"coords has duplicate voxels (e.g. row {first}: {coords[first].tolist()})")
    if method == "dense":
        table = VoxelTable(shape, b, m, "dense", halo=int(halo))
        padded = b * (X + 2 * halo) * (Y + 2 * halo) * (Z + 2 * halo)
        volume = torch.full((padded,), -1, dtype=torch.int32, device=coords.device)
        volume[_padded_keys(coords, table)] = torch.arange(m, dtype=torch.int32, device=coords.device)
        return VoxelTable(shape, b, m, "dense", halo=int(halo), volume=volume)
    return VoxelTable(shape, b, m, "sorted", sorted_keys=sorted_keys, sorted_rows=order)


def lookup_voxels(table: VoxelTable, coords: Tensor) -> Tensor:
    """(..., 4) integer ``(b, x, y, z)`` -> (...) int64 row in the table, ``-1`` where there is none.

    Coordinates outside the grid or the batch range are legal and give ``-1`` (neighbourhood searches
    step over the border).
    """
    lead = coords.shape[:-1]
    c = coords.reshape(-1, 4).long()
    X, Y, Z = table.spatial_shape
    upper = torch.tensor((table.batch_size, X, Y, Z), device=c.device)
    inside = ((c >= 0) & (c < upper)).all(dim=1)
    out = torch.full((c.shape[0],), -1, dtype=torch.long, device=c.device)
    if table.num_rows == 0 or c.shape[0] == 0:
        return out.reshape(lead)
    if table.method == "dense":
        assert table.volume is not None
        out[inside] = table.volume[_padded_keys(c[inside], table)].long()
    else:
        keys = linear_keys(c[inside], table.spatial_shape)
        assert table.sorted_keys is not None and table.sorted_rows is not None
        pos = torch.searchsorted(table.sorted_keys, keys).clamp_(max=table.num_rows - 1)
        hit = table.sorted_keys[pos] == keys
        out[inside] = torch.where(hit, table.sorted_rows[pos], torch.full_like(pos, -1))
    return out.reshape(lead)


def lookup_neighbours(table: VoxelTable, coords: Tensor, offsets: Tensor) -> Tensor:
    """Rows at ``coords + offsets`` for every pair: (A, 4) ``(b, x, y, z)`` and (S, 3) -> (A, S) int64.

    The same as ``lookup_voxels(table, coords[:, None] + [0, *offset])`` without building the
    (A, S, 4) candidate tensor: per-axis sums, a bounds mask and the linear key are formed directly.
    ``-1`` where a neighbour is outside the grid or not in the table.
    """
    c = coords.long()
    o = offsets.long().to(c.device)
    X, Y, Z = table.spatial_shape
    a, s = int(c.shape[0]), int(o.shape[0])
    if table.num_rows == 0 or a == 0 or s == 0:
        return torch.full((a, s), -1, dtype=torch.long, device=c.device)
    h = table.halo
    if table.method == "dense" and h > 0 and int(o.abs().max()) <= h:
        # the halo absorbs every step over the border: coords must be inside the grid (checked by callers)
        assert table.volume is not None
        o_key = (o[:, 0] * (Y + 2 * h) + o[:, 1]) * (Z + 2 * h) + o[:, 2]
        return table.volume[_padded_keys(c, table)[:, None] + o_key[None]].long()
    x = c[:, 1:2] + o[None, :, 0]
    y = c[:, 2:3] + o[None, :, 1]
    z = c[:, 3:4] + o[None, :, 2]
    inside = (x >= 0) & (x < X) & (y >= 0) & (y < Y) & (z >= 0) & (z < Z)
    inside &= (c[:, 0:1] >= 0) & (c[:, 0:1] < table.batch_size)
    if table.method == "dense":
        assert table.volume is not None
        Xp, Yp, Zp = X + 2 * h, Y + 2 * h, Z + 2 * h
        keys = ((c[:, 0:1] * Xp + x + h) * Yp + y + h) * Zp + z + h
        keys = torch.where(inside, keys, torch.zeros_like(keys))  # any in-range key; masked below
        rows = table.volume[keys].long()
    else:
        assert table.sorted_keys is not None and table.sorted_rows is not None
        keys = ((c[:, 0:1] * X + x) * Y + y) * Z + z
        keys = torch.where(inside, keys, torch.zeros_like(keys))  # any in-range key; masked below
        pos = torch.searchsorted(table.sorted_keys, keys.reshape(-1)).clamp_(max=table.num_rows - 1).reshape(a, s)
        rows = torch.where(table.sorted_keys[pos] == keys, table.sorted_rows[pos], torch.full_like(pos, -1))
    return torch.where(inside, rows, torch.full_like(rows, -1))
