"""Per-range evaluation: nested bird's-eye-view windows around the lidar, filled in one pass.

A range ``r`` keeps the voxels whose centre lies in ``GridSpec.range_mask(r, mode)``:

- ``square`` (default): the centred square window of side ``r``: ``|x| <= r/2`` and ``|y| <= r/2``
  (25 m -> 50 x 50 voxel columns of the nuScenes grid; 100 m -> the whole 100 m x 100 m grid).
- ``radial``: the BEV distance ``sqrt(x^2 + y^2) <= r/2`` (the same half-side, read as a radius).

A centre exactly on the boundary is inside. Height is not restricted. Both kinds of window grow with
``r``, so the windows are nested: each voxel gets the index of the smallest window that holds it (or
``len(ranges)`` when none does), one confusion matrix is counted per such ring, and the matrix of range
``i`` is the sum of rings ``0..i``. The last row is always the whole grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np

from tacocc.grid import GridSpec

RANGE_MODES = ("square", "radial")


@dataclass(frozen=True)
class RangeRings:
    """The ring index of every voxel of a grid for a set of nested ranges."""

    ranges: Tuple[float, ...]  # ascending, unique
    mode: str
    rings: np.ndarray  # (X*Y*Z,) int64 in 0..len(ranges); C-order flattening of (X, Y, Z)

    @property
    def num_rings(self) -> int:
        return len(self.ranges) + 1

    @property
    def labels(self) -> Tuple[str, ...]:
        """Row names of ``cumulative``'s result: one per range, then ``all``."""
        return tuple(f"{range_label(r)}" for r in self.ranges) + ("all",)


def range_label(range_m: float) -> str:
    """25.0 -> '25m', 12.5 -> '12.5m'."""
    return f"{float(range_m):g}m"


def check_ranges(ranges: Sequence[float], mode: str) -> Tuple[float, ...]:
    """Validate and sort the requested ranges (metres, positive, unique)."""
    if mode not in RANGE_MODES:
        raise ValueError(f"range mode must be one of {RANGE_MODES}, got {mode!r}")
    values = [float(r) for r in ranges]
    if any(not np.isfinite(r) or r <= 0 for r in values):
        raise ValueError(f"ranges must be positive numbers of metres, got {list(ranges)}")
    if len(set(values)) != len(values):
        raise ValueError(f"ranges must be unique, got {list(ranges)}")
    return tuple(sorted(values))


def range_rings(grid: GridSpec, ranges: Sequence[float], mode: str = "square") -> RangeRings:
    """Ring index per voxel (see the module docstring); ``ranges`` in metres, any order."""
    ordered = check_ranges(ranges, mode)
    rings = np.zeros(grid.shape, dtype=np.int64)
    for r in ordered:
        # Nested windows: a voxel outside window i is outside every smaller one, so counting the
        # windows that miss it gives the index of the smallest window that holds it.
        rings += ~grid.range_mask(r, mode)
    return RangeRings(ordered, mode, rings.reshape(-1))


def cumulative(ring_confusion: np.ndarray) -> np.ndarray:
    """(R+1, C, C) confusion per ring -> (R+1, C, C) per range (row i: within range i; last: all)."""
    return np.cumsum(np.asarray(ring_confusion, dtype=np.int64), axis=0)
