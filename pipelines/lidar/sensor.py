"""The spinning lidars prep reads, as numbers: beams, elevations, azimuth step, what a file holds.

Prep derives from them what depends on the sensor: how far apart real neighbouring returns lie (the
denoiser's neighbourhood, ``tacocc_prep.lidar.LidarConfig.outlier_slope``) and what a file of that sensor
may contain (``check_columns``: the ring index below the beam count, the intensity within its range).

- ``hdl32e()``: nuScenes LIDAR_TOP. 32 beams from +10.67 to -30.67 degrees (1.33 degrees apart), 20 Hz,
  about 1,085 firings per revolution (0.33 degrees), up to 70 m; files hold x, y, z, intensity (0..255)
  and the ring index (0..31).
- ``hdl64e()``: KITTI's velodyne. 64 beams from +2.0 to -24.8 degrees (two blocks, about 0.42 degrees
  apart on average), 10 Hz, about 2,160 firings per revolution per beam (0.17 degrees, counted on the
  SemanticKITTI scans), up to 120 m; files hold x, y, z and the remission (0..1), no ring index.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from tacocc.errors import DataError


@dataclass(frozen=True)
class LidarSensor:
    name: str
    beams: int
    elevation_max_deg: float
    elevation_min_deg: float
    azimuth_step_deg: float  # between firings of one beam, at the recorded spin rate
    intensity_max: float  # the 4th column's range is [0, intensity_max]
    ring_column: bool  # a 5th column holds the beam (ring) index
    max_range_m: float = 100.0  # the datasheet's range: beyond it a return is lost, not absent

    def __post_init__(self) -> None:
        if self.beams < 1 or self.elevation_max_deg <= self.elevation_min_deg or self.azimuth_step_deg <= 0:
            raise ValueError(
                f"LidarSensor {self.name!r}: beams >= 1, max elevation above min and a positive azimuth step needed"
            )

    @property
    def beam_step_rad(self) -> float:
        """The mean angle between neighbouring beams, in radians."""
        return float(np.deg2rad((self.elevation_max_deg - self.elevation_min_deg) / max(self.beams - 1, 1)))

    @property
    def azimuth_step_rad(self) -> float:
        return float(np.deg2rad(self.azimuth_step_deg))

    @property
    def columns(self) -> int:
        return 5 if self.ring_column else 4


def hdl32e() -> LidarSensor:
    """nuScenes' LIDAR_TOP (Velodyne HDL-32E at 20 Hz)."""
    return LidarSensor("HDL-32E", 32, 10.67, -30.67, 0.33, 255.0, True, max_range_m=70.0)


def hdl64e() -> LidarSensor:
    """KITTI's velodyne (Velodyne HDL-64E S2 at 10 Hz)."""
    return LidarSensor("HDL-64E", 64, 2.0, -24.8, 0.17, 1.0, False, max_range_m=120.0)


def check_columns(
    data: np.ndarray, sensor: LidarSensor, path: Path, token: Optional[str] = None, first: int = 0
) -> None:
    """Raise ``DataError(path, ..., token)`` unless the (N, columns) float32 ``data`` looks like the
    sensor's: the intensity (column 4, in the file's units) within [0, intensity_max] and, where the
    sensor writes one, the ring (column 5) an integer in [0, beams). A file of another column count
    whose size happens to divide by the row size reads as shifted columns and fails these checks."""
    if len(data) == 0:
        return
    intensity = data[:, 3]
    bad = ~((intensity >= 0) & (intensity <= sensor.intensity_max))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError(
            path,
            f"column 4 (intensity) holds {float(intensity[i]):.6g} at point {first + i}, outside "
            f"{sensor.name}'s 0..{sensor.intensity_max:g}: not this sensor's file, or not "
            f"{sensor.columns} columns",
            token,
        )
    if sensor.ring_column:
        ring = data[:, 4]
        bad = ~((ring >= 0) & (ring < sensor.beams) & (ring == np.floor(ring)))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(
                path,
                f"column 5 (ring) holds {float(ring[i]):.6g} at point {first + i}, not a beam index "
                f"0..{sensor.beams - 1} of the {sensor.name}: not this sensor's file, or not "
                f"{sensor.columns} columns (a 4-column file of a size that divides by 20 bytes "
                f"reads like this)",
                token,
            )
