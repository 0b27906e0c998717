"""Read: a lidar file -> (N, columns) float32, checked as the devkit does not check it."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from tacocc.errors import DataError, PathLike

from .sensor import LidarSensor, check_columns

PCD_COLUMNS = 5  # x, y, z, intensity, ring index


def read_pcd_bin(
    path: PathLike, token: Optional[str] = None, columns: int = PCD_COLUMNS, sensor: Optional[LidarSensor] = None
) -> np.ndarray:
    """A nuScenes ``.pcd.bin`` -> (N, 5) float32 x, y, z, intensity, ring (``columns=4``: a KITTI
    velodyne ``.bin``, x, y, z, remission).

    Raises ``DataError(path, ..., token)`` when the file is missing, empty, or its size is not a multiple
    of ``columns`` float32 (20 bytes for nuScenes): a truncated file or one with another column count,
    which the devkit's ``reshape((-1, 5))`` would misread without a word. With ``sensor``, also when the
    columns are not that sensor's (``tacocc_prep.lidar.sensor.check_columns``): a 4-column file of a size
    that divides by 20 bytes reads as shifted columns, whose "ring" is no beam index.
    """
    p = Path(path)
    try:
        size = p.stat().st_size
    except FileNotFoundError:
        raise DataError(p, "lidar file is missing", token) from None
    except OSError as exc:
        raise DataError(p, f"cannot read lidar file ({exc.strerror})", token) from None
    row = columns * 4
    if not p.is_file():
        raise DataError(p, "lidar path is not a file", token)
    if size == 0:
        raise DataError(p, "lidar file is empty", token)
    if size % row:
        raise DataError(
            p,
            f"lidar file has {size} bytes, not a multiple of {row} ({columns} float32 per point): "
            f"truncated, or not {columns} columns",
            token,
        )
    try:
        data = np.fromfile(p, dtype="<f4")
    except OSError as exc:
        raise DataError(p, f"cannot read lidar file ({exc.strerror})", token) from None
    if data.size * 4 != size:  # the file was cut or rewritten while we read it
        raise DataError(p, f"lidar file changed while being read ({data.size * 4} bytes, then {size})", token)
    points = data.reshape(-1, columns).astype(np.float32, copy=False)
    if sensor is not None:
        check_columns(points, sensor, p, token)
    return points
