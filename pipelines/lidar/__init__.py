"""Lidar prep for `tacocc-prep`: one keyframe's points from its files to the voxels the lidar branch reads.

The model's lidar branch takes the keyframe plus the 9 sweeps before it (``nsweeps=10``), aggregated
into the keyframe's lidar frame with ego-motion compensation and a time-lag feature, then cleaned and
voxelized on the grid the preset's lidar branch takes (its input grid, finer than the label grid). The files follow the stages in order:

- ``sensor.py``: the spinning lidars as numbers (beams, elevations, what a file holds);
- ``config.py``: ``LidarConfig``, how every stage below is set, and the vehicles' body boxes;
- ``read.py``: ``read_pcd_bin``, a lidar file -> (N, 5) float32 x, y, z, intensity, ring (or KITTI's
  4 columns), with the checks the devkit skips (it reshapes any byte count into 5 columns);
- ``aggregate.py``: ``aggregate_refs`` / ``aggregate_sweeps``, the sweeps in the keyframe's frame,
  each point remembering its file and row;
- ``screen.py``: the cheap tests of the denoiser (non-finite, too close, the vehicle, mirror ghosts,
  out of range) in one pass;
- ``denoise.py``: ``denoise``, the screen and then the isolated returns, with the reason for each drop;
- ``voxelize.py``: ``voxelize``, the occupied voxels with the features the lidar branch computes from
  the points (``tacocc.ops.voxelize.dynamic_voxelize``'s, bit for bit);
- ``compiled.py``: the numba switch (``AVAILABLE``, ``TACOCC_NUMBA=0``) and the loops stages share.

Each stage file holds its numba loops beside their numpy twins; both give the same bytes.
"""

from .aggregate import LIDAR_CHANNEL, POINT_FEATURES, AggregatedSweeps, LidarFileRef, aggregate_refs, aggregate_sweeps
from .config import (
    KITTI_EGO_BOX_MAX,
    KITTI_EGO_BOX_MIN,
    NUSCENES_EGO_BOX_MAX,
    NUSCENES_EGO_BOX_MIN,
    OUTLIER_SEARCHES,
    LidarConfig,
)
from .denoise import DenoiseResult, denoise, denoise_points
from .read import PCD_COLUMNS, read_pcd_bin
from .screen import KEPT, REASONS, ego_box
from .sensor import LidarSensor, check_columns, hdl32e, hdl64e
from .voxelize import LidarVoxels, voxelize

__all__ = [
    "LidarConfig",
    "LidarSensor",
    "hdl32e",
    "hdl64e",
    "check_columns",
    "read_pcd_bin",
    "LidarFileRef",
    "AggregatedSweeps",
    "aggregate_refs",
    "aggregate_sweeps",
    "ego_box",
    "denoise",
    "denoise_points",
    "DenoiseResult",
    "REASONS",
    "KEPT",
    "OUTLIER_SEARCHES",
    "LidarVoxels",
    "voxelize",
    "LIDAR_CHANNEL",
    "PCD_COLUMNS",
    "POINT_FEATURES",
    "NUSCENES_EGO_BOX_MIN",
    "NUSCENES_EGO_BOX_MAX",
    "KITTI_EGO_BOX_MIN",
    "KITTI_EGO_BOX_MAX",
]
