"""`GridSpec`: a regular voxel grid over a metric range, with world <-> index maps and range masks.

Conventions (SurroundOcc / nuScenes-Occupancy): the grid lives in the lidar frame (x right, y forward,
z up for LIDAR_TOP), index (i, j, k) covers ``[lo + i*size, lo + (i+1)*size)`` along each axis, and a
voxel's centre is ``lo + (i + 0.5) * size``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

Range6 = Tuple[float, float, float, float, float, float]
Vec3 = Tuple[float, float, float]


@dataclass(frozen=True)
class GridSpec:
    """A voxel grid. ``pc_range`` is (x_min, y_min, z_min, x_max, y_max, z_max) in metres."""

    pc_range: Range6
    voxel_size: Vec3

    def __post_init__(self) -> None:
        if len(self.pc_range) != 6 or len(self.voxel_size) != 3:
            raise ValueError("GridSpec needs pc_range of 6 numbers and voxel_size of 3")
        lo, hi = np.asarray(self.pc_range[:3]), np.asarray(self.pc_range[3:])
        size = np.asarray(self.voxel_size, dtype=np.float64)
        if np.any(size <= 0) or np.any(hi <= lo):
            raise ValueError(f"GridSpec: empty range {self.pc_range} or voxel size {self.voxel_size}")
        cells = (hi - lo) / size
        if np.any(np.abs(cells - np.round(cells)) > 1e-6):
            raise ValueError(f"GridSpec: range {self.pc_range} is not a whole number of {self.voxel_size} voxels")

    # --- derived sizes -------------------------------------------------------------------------
    @property
    def lower(self) -> np.ndarray:
        return np.asarray(self.pc_range[:3], dtype=np.float64)

    @property
    def upper(self) -> np.ndarray:
        return np.asarray(self.pc_range[3:], dtype=np.float64)

    @property
    def size(self) -> np.ndarray:
        return np.asarray(self.voxel_size, dtype=np.float64)

    @property
    def shape(self) -> Tuple[int, int, int]:
        cells = np.round((self.upper - self.lower) / self.size).astype(int)
        return int(cells[0]), int(cells[1]), int(cells[2])

    @property
    def num_voxels(self) -> int:
        x, y, z = self.shape
        return x * y * z

    def scaled(self, factor: int) -> "GridSpec":
        """The same range with voxels ``factor`` times larger (a coarser level of a cascade)."""
        if factor < 1 or any(n % factor for n in self.shape):
            raise ValueError(f"GridSpec.scaled: {self.shape} is not divisible by {factor}")
        return GridSpec(self.pc_range, tuple(float(s) * factor for s in self.voxel_size))  # type: ignore[arg-type]

    # --- world <-> index -----------------------------------------------------------------------
    def world_to_index(self, points: np.ndarray) -> np.ndarray:
        """(N, >=3) metric points -> (N, 3) int64 voxel indices (floor); may lie outside the grid."""
        pts = np.asarray(points, dtype=np.float64)[..., :3]
        return np.floor((pts - self.lower) / self.size).astype(np.int64)

    def index_to_world(self, index: np.ndarray) -> np.ndarray:
        """(N, 3) voxel indices -> (N, 3) float64 voxel centres."""
        idx = np.asarray(index, dtype=np.float64)
        return self.lower + (idx + 0.5) * self.size

    def contains_index(self, index: np.ndarray) -> np.ndarray:
        """(N, 3) indices -> (N,) bool: inside ``[0, shape)`` on every axis."""
        idx = np.asarray(index)
        return np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=-1)

    def contains_points(self, points: np.ndarray) -> np.ndarray:
        """(N, >=3) metric points -> (N,) bool: inside the half-open range ``[lower, upper)``."""
        pts = np.asarray(points, dtype=np.float64)[..., :3]
        return np.all((pts >= self.lower) & (pts < self.upper), axis=-1)

    def centers(self) -> np.ndarray:
        """(X, Y, Z, 3) float64 voxel centres."""
        axes = [self.lower[a] + (np.arange(n) + 0.5) * self.size[a] for a, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    # --- range masks ---------------------------------------------------------------------------
    def range_mask(self, range_m: float, mode: str = "square") -> np.ndarray:
        """(X, Y, Z) bool mask of voxels within ``range_m`` metres of the origin in bird's-eye view.

        ``square``: a centred square window whose side is ``range_m``: a voxel counts when its centre
        has ``|x| <= range_m / 2`` and ``|y| <= range_m / 2`` (so ``25`` is the 25 m x 25 m window).
        ``radial``: the BEV distance of the centre, ``sqrt(x^2 + y^2) <= range_m / 2``: the same
        half-side read as a radius, so both modes agree on which ranges they call 25, 50, 100.
        """
        if range_m <= 0:
            raise ValueError(f"range must be positive, got {range_m}")
        c = self.centers()
        # a centre on the boundary is inside; the tolerance absorbs float error in the centres
        # (on a 0.2 m grid the centre at 5.1 m computes as 5.1000000000000005)
        half = range_m / 2.0 + 1e-9
        x, y = c[..., 0], c[..., 1]
        if mode == "square":
            bev = (np.abs(x) <= half) & (np.abs(y) <= half)
        elif mode == "radial":
            bev = np.hypot(x, y) <= half
        else:
            raise ValueError(f"range mode must be 'square' or 'radial', got {mode!r}")
        return bev


def nuscenes_occ_grid() -> GridSpec:
    """SurroundOcc's nuScenes grid: [-50, -50, -5, 50, 50, 3] m at 0.5 m -> 200 x 200 x 16."""
    return GridSpec((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.5, 0.5, 0.5))


def occ3d_grid() -> GridSpec:
    """Occ3D-nuScenes' grid, in the keyframe's ego frame (x forward, y left, z up):
    [-40, -40, -1, 40, 40, 5.4] m at 0.4 m -> 200 x 200 x 16."""
    return GridSpec((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.4, 0.4, 0.4))


def semantickitti_grid() -> GridSpec:
    """SemanticKITTI SSC grid: [0, -25.6, -2, 51.2, 25.6, 4.4] m at 0.2 m -> 256 x 256 x 32."""
    return GridSpec((0.0, -25.6, -2.0, 51.2, 25.6, 4.4), (0.2, 0.2, 0.2))
