"""`PrepConfig`: what decides the bytes of a cache, and its presets (a preset is a function)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Tuple

from tacocc.grid import nuscenes_occ_grid, occ3d_grid, semantickitti_grid
from tacocc.labelsets import LABELSETS

from .cameras import CROP_MODES
from .lidar import KITTI_EGO_BOX_MAX, KITTI_EGO_BOX_MIN, LidarConfig
from .lidar_sensor import hdl64e
from .sky import SkyMaskConfig


@dataclass(frozen=True)
class PrepConfig:
    labelset: str = "nuscenes"  # what the labels mean (tacocc/labelsets.py): nuscenes, occ3d or semantickitti
    image_width: int = 256
    image_height: int = 144
    crop: str = "top"
    jpeg_quality: int = 95
    samples_per_shard: int = 16
    row_group_size: int = 2  # samples per Parquet row group: the unit a reader seeks to
    label_range: Tuple[float, ...] = nuscenes_occ_grid().pc_range
    label_voxel: Tuple[float, ...] = nuscenes_occ_grid().voxel_size
    lidar: LidarConfig = field(default_factory=LidarConfig)
    sky: SkyMaskConfig = field(default_factory=SkyMaskConfig)

    def __post_init__(self) -> None:
        if self.labelset not in LABELSETS:
            raise ValueError(f"labelset must be one of {', '.join(LABELSETS)}, got {self.labelset!r}")
        if self.crop not in CROP_MODES:
            raise ValueError(f"crop must be one of {', '.join(CROP_MODES)}, got {self.crop!r}")
        if not (16 <= self.image_width <= 8192 and 16 <= self.image_height <= 8192):
            raise ValueError(f"--image-size must be between 16x16 and 8192x8192, got {self.image_width}x{self.image_height}")
        if self.samples_per_shard < 1 or self.row_group_size < 1:
            raise ValueError("samples_per_shard and row_group_size must be >= 1")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 1..100, got {self.jpeg_quality}")

    def to_dict(self) -> dict:
        return asdict(self)


def tiny() -> PrepConfig:
    """For CPU training: 256x144 images (the `tiny` model preset)."""
    return PrepConfig()


def paper() -> PrepConfig:
    """The paper's input: 1600x896 images (900-row nuScenes images scaled 1:1 and 4 top rows cropped)."""
    return replace(PrepConfig(), image_width=1600, image_height=896, samples_per_shard=64, row_group_size=2)


def kitti() -> PrepConfig:
    """SemanticKITTI for CPU training (the `kitti` model preset): image_2 (about 1241 x 376) scaled to
    384 x 116 and cropped to 384 x 112 from the top; one velodyne scan (the SSC benchmark's input); the
    256 x 256 x 32 label grid."""
    grid = semantickitti_grid()
    lidar = LidarConfig(nsweeps=1, sensor=hdl64e(), point_columns=4, intensity_scale=255.0, pc_range=grid.pc_range,
                        ego_box_min=KITTI_EGO_BOX_MIN, ego_box_max=KITTI_EGO_BOX_MAX, ground_z=KITTI_EGO_BOX_MIN[2])
    return PrepConfig(labelset="semantickitti", image_width=384, image_height=112, label_range=grid.pc_range,
                      label_voxel=grid.voxel_size, lidar=lidar)


def kitti_paper() -> PrepConfig:
    """SemanticKITTI at full resolution: 1216 x 352 (every KITTI image size scales to at least 367 rows)."""
    return replace(kitti(), image_width=1216, image_height=352, samples_per_shard=64)


# Where prep keeps points, in the keyframe's lidar frame, before moving them to the ego frame of Occ3D's
# grid ([-40, 40] x [-40, 40] x [-1, 5.4] m): the grid seen from a roof lidar about 1 m ahead of the ego
# origin and 1.8 m up (nuScenes: (0.94, 0, 1.84) m), with room for other mountings. The exact crop is
# the grid's, in the ego frame, after the move.
OCC3D_LIDAR_RANGE = (-42.0, -42.0, -3.5, 42.0, 42.0, 4.5)


def occ3d(base: PrepConfig) -> PrepConfig:
    """``base`` (image size, shards) with Occ3D-nuScenes labels: the 200 x 200 x 16 grid at 0.4 m in the ego
    frame; points, voxels and camera matrices in that frame too."""
    grid = occ3d_grid()
    return replace(base, labelset="occ3d", label_range=grid.pc_range, label_voxel=grid.voxel_size,
                   lidar=replace(base.lidar, pc_range=OCC3D_LIDAR_RANGE))


PRESETS = {"tiny": tiny, "paper": paper}
KITTI_PRESETS = {"kitti": kitti, "kitti-paper": kitti_paper}
