"""`PrepConfig`: what decides the bytes of a cache, built from a named preset (`tacocc.presets`).

The preset says the image size (the model's input, height x width), the shard size and the grid its lidar
branch voxelizes on (prep voxelizes there, so the cache holds the branch's input); the label set it
predicts decides the label grid and the lidar setting (nuScenes' 10 sweeps, or one HDL-64E scan for
SemanticKITTI). The cache's manifest records the config, preset name and voxel grid included.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Dict, Optional, Tuple

from tacocc.grid import GridSpec
from tacocc.labelsets import LABELSETS, NUSCENES, OCC3D, SEMANTICKITTI
from tacocc.presets import PRESETS, preset_by_name

from .cameras import CROP_MODES
from .lidar import KITTI_EGO_BOX_MAX, KITTI_EGO_BOX_MIN, LidarConfig
from .lidar.sensor import hdl64e
from .sky import SkyMaskConfig

MAX_VOXEL_INDEX = 65535  # the cache stores voxel indices as uint16


@dataclass(frozen=True)
class PrepConfig:
    labelset: str = "nuscenes"  # what the labels mean (tacocc/labelsets.py): nuscenes, occ3d or semantickitti
    image_width: int = 256
    image_height: int = 144
    crop: str = "top"
    jpeg_quality: int = 95
    samples_per_shard: int = 16
    row_group_size: int = 2  # samples per Parquet row group: the unit a reader seeks to
    label_range: Tuple[float, ...] = NUSCENES.grid.pc_range
    label_voxel: Tuple[float, ...] = NUSCENES.grid.voxel_size
    lidar: LidarConfig = field(default_factory=LidarConfig)
    sky: SkyMaskConfig = field(default_factory=SkyMaskConfig)
    preset: Optional[str] = None  # the `tacocc.presets` name it was made from (None: built by hand)
    # The voxel grid: the preset's lidar branch input grid (`Preset.lidar_grid`), in the labels' frame.
    # max_points_per_voxel None averages every point, as the branch does; a cap makes voxels it does not read.
    voxel_range: Tuple[float, ...] = PRESETS["tiny"].lidar_grid.pc_range
    voxel_size: Tuple[float, ...] = PRESETS["tiny"].lidar_grid.voxel_size
    max_points_per_voxel: Optional[int] = None

    def __post_init__(self) -> None:
        if self.labelset not in LABELSETS:
            raise ValueError(f"labelset must be one of {', '.join(LABELSETS)}, got {self.labelset!r}")
        if self.crop not in CROP_MODES:
            raise ValueError(f"crop must be one of {', '.join(CROP_MODES)}, got {self.crop!r}")
        if not (16 <= self.image_width <= 8192 and 16 <= self.image_height <= 8192):
            raise ValueError(
                f"--image-size must be between 16x16 and 8192x8192, got {self.image_width}x{self.image_height}"
            )
        if self.samples_per_shard < 1 or self.row_group_size < 1:
            raise ValueError("samples_per_shard and row_group_size must be >= 1")
        if self.preset is not None and self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 1..100, got {self.jpeg_quality}")
        if self.max_points_per_voxel is not None and self.max_points_per_voxel < 1:
            raise ValueError(f"max_points_per_voxel must be >= 1 or None, got {self.max_points_per_voxel}")
        if max(self.voxel_grid.shape) > MAX_VOXEL_INDEX + 1:  # also raises when the range is no whole number of voxels
            raise ValueError(
                f"the voxel grid {self.voxel_grid.shape} has more than {MAX_VOXEL_INDEX + 1} voxels along an axis"
            )

    @property
    def voxel_grid(self) -> GridSpec:
        """The grid prep voxelizes the lidar on."""
        return GridSpec(tuple(self.voxel_range), tuple(self.voxel_size))  # type: ignore[arg-type]

    def to_dict(self) -> dict:
        return asdict(self)


def _nuscenes() -> PrepConfig:
    """nuScenes with SurroundOcc labels: 10 lidar sweeps, the 200 x 200 x 16 grid at 0.5 m."""
    return PrepConfig()


def _semantickitti() -> PrepConfig:
    """SemanticKITTI: image_2 (about 1241 x 376) scaled to the preset's width and cropped from the top;
    one velodyne scan (the SSC benchmark's input); the 256 x 256 x 32 label grid."""
    grid = SEMANTICKITTI.grid
    lidar = LidarConfig(
        nsweeps=1,
        sensor=hdl64e(),
        point_columns=4,
        intensity_scale=255.0,
        pc_range=grid.pc_range,
        ego_box_min=KITTI_EGO_BOX_MIN,
        ego_box_max=KITTI_EGO_BOX_MAX,
        ground_z=KITTI_EGO_BOX_MIN[2],
    )
    voxels = PRESETS["kitti"].lidar_grid
    return PrepConfig(
        labelset="semantickitti",
        label_range=grid.pc_range,
        label_voxel=grid.voxel_size,
        lidar=lidar,
        voxel_range=voxels.pc_range,
        voxel_size=voxels.voxel_size,
    )


# Where prep keeps points, in the keyframe's lidar frame, before moving them to the ego frame of Occ3D's
# grid ([-40, 40] x [-40, 40] x [-1, 5.4] m): the grid seen from a roof lidar about 1 m ahead of the ego
# origin and 1.8 m up (nuScenes: (0.94, 0, 1.84) m), with room for other mountings. The exact crop is
# the grid's, in the ego frame, after the move.
OCC3D_LIDAR_RANGE = (-42.0, -42.0, -3.5, 42.0, 42.0, 4.5)


def occ3d(base: PrepConfig) -> PrepConfig:
    """``base`` (image size, shards) with Occ3D-nuScenes labels: the 200 x 200 x 16 grid at 0.4 m in the ego
    frame; points, voxels and camera matrices in that frame too, the voxels on the `occ3d` preset's lidar
    grid (the model that reads Occ3D labels)."""
    grid, voxels = OCC3D.grid, PRESETS["occ3d"].lidar_grid
    return replace(
        base,
        labelset="occ3d",
        label_range=grid.pc_range,
        label_voxel=grid.voxel_size,
        lidar=replace(base.lidar, pc_range=OCC3D_LIDAR_RANGE),
        voxel_range=voxels.pc_range,
        voxel_size=voxels.voxel_size,
    )


def _occ3d() -> PrepConfig:
    return occ3d(_nuscenes())


_BY_LABELSET: Dict[str, Callable[[], PrepConfig]] = {
    "nuscenes": _nuscenes,
    "semantickitti": _semantickitti,
    "occ3d": _occ3d,
}


def for_preset(name: str) -> PrepConfig:
    """The prep config of a `tacocc.presets` preset: its label set's setting at its image size, shard size
    and lidar grid. (nuScenes images, 1600 x 900, scaled 1:1 and 4 top rows cropped give `paper`'s 896 x 1600.)"""
    preset = preset_by_name(name)
    h, w = preset.image_hw
    return replace(
        _BY_LABELSET[preset.labelset](),
        preset=preset.name,
        image_width=w,
        image_height=h,
        samples_per_shard=preset.samples_per_shard,
        voxel_range=preset.lidar_grid.pc_range,
        voxel_size=preset.lidar_grid.voxel_size,
    )


def presets_for(labelsets) -> Tuple[str, ...]:
    """The preset names whose label set is one of ``labelsets`` (a prep subcommand's choices)."""
    return tuple(n for n, p in PRESETS.items() if p.labelset in labelsets)


def tiny() -> PrepConfig:
    """The `tiny` preset's prep config (256 x 144 images for CPU training)."""
    return for_preset("tiny")
