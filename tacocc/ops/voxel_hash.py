"""A lookup table from integer voxel coordinates ``(batch, x, y, z)`` to row indices.

The kNN search and the sparse convolution rulebooks both ask "which row, if any, sits at this voxel?"
for many voxels at once. Two layouts answer it, both exact and device-agnostic:

- ``dense``: a flat ``int32`` volume of ``B * X * Y * Z`` entries holding the row or ``-1``; a lookup is
  one gather. Used when the volume is small next to the number of rows (the paper's 128 x 128 x 16 grid
  is 262k entries per sample).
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


def check_coords(coords: Tensor, spatial_shape: Sequence[int], name: str = "coords",
                 batch_size: Optional[int] = None) -> Shape3:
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
        lo = coords.min(dim=0).values
        hi = coords.max(dim=0).values
        if bool((lo < 0).any()):
            raise ValueError(f"{name} has negative entries (min per column {lo.tolist()})")
        limit = torch.tensor((batch_size if batch_size is not None else hi[0].item() + 1,) + shape,
                             device=coords.device)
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
    volume: Optional[Tensor] = None  # dense: (B*X*Y*Z,) int32, row or -1
    sorted_keys: Optional[Tensor] = None  # sorted: (M,) int64 ascending
    sorted_rows: Optional[Tensor] = None  # sorted: (M,) int64, the row of each sorted key


def build_voxel_table(coords: Tensor, spatial_shape: Sequence[int], batch_size: Optional[int] = None,
                      method: str = "auto") -> VoxelTable:
    """Indexes the rows of ``coords`` (M, 4) ``(b, x, y, z)`` by voxel.

    ``batch_size`` defaults to ``max(b) + 1``. ``method`` is ``"dense"``, ``"sorted"`` or ``"auto"``
    (dense when ``B*X*Y*Z <= max(2**23, 32 * M)``). Coordinates must be unique: a duplicate raises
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
        volume = torch.full((total,), -1, dtype=torch.int32, device=coords.device)
        volume[keys] = torch.arange(m, dtype=torch.int32, device=coords.device)
        return VoxelTable(shape, b, m, "dense", volume=volume)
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
    keys = linear_keys(c[inside], table.spatial_shape)
    if table.method == "dense":
        assert table.volume is not None
        out[inside] = table.volume[keys].long()
    else:
        assert table.sorted_keys is not None and table.sorted_rows is not None
        pos = torch.searchsorted(table.sorted_keys, keys).clamp_(max=table.num_rows - 1)
        hit = table.sorted_keys[pos] == keys
        out[inside] = torch.where(hit, table.sorted_rows[pos], torch.full_like(pos, -1))
    return out.reshape(lead)
