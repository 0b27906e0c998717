"""``LidarConfig``: how sweeps are aggregated, screened and denoised, and the vehicles' boxes. (The grid
the points are voxelized on is the model's: ``PrepConfig.voxel_grid``.)"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from tacocc.grid import Range6, Vec3, nuscenes_occ_grid

from .sensor import LidarSensor, hdl32e

OUTLIER_SEARCHES = ("spherical", "open3d")  # how denoise finds the isolated points (denoise.py)

# The body of the nuScenes vehicle as a box in its ego frame (x forward, y left, z up from the ground the
# ego poses sit on), in metres: the numbers of pipelines/synth/nuscenes/rig.py (EGO_BOX_MIN/MAX), copied because
# production code does not import the synthetic world.
NUSCENES_EGO_BOX_MIN: Vec3 = (-1.0, -0.95, 0.0)
NUSCENES_EGO_BOX_MAX: Vec3 = (3.8, 0.95, 1.75)
# The KITTI recording car (a VW Passat wagon) in its velodyne frame (x forward, y left, z up; the
# HDL-64E sits 1.73 m above the road, about 0.2 m above the roof). Prep for SemanticKITTI uses the
# velodyne frame as the ego frame (sensor_to_ego = identity).
KITTI_EGO_BOX_MIN: Vec3 = (-2.9, -0.95, -1.73)
KITTI_EGO_BOX_MAX: Vec3 = (1.9, 0.95, -0.15)


@dataclass(frozen=True)
class LidarConfig:
    """How sweeps are aggregated and cleaned. All lengths in metres.

    Outlier removal drops a point when fewer than ``outlier_neighbors`` other points lie within
    ``r(d) = max(outlier_radius, outlier_slope * d)`` of it, ``d`` its distance from the keyframe
    sensor. Real returns thin out with range (the beams diverge), spurious ones are isolated at any
    range. The slope comes from the sensor (``outlier_slope``): neighbouring returns on a surface lie
    one azimuth step or one beam apart, farther where the beam grazes rough ground or meets scattered
    leaves; ``outlier_radius_per_m`` overrides it. The count comes from the sweeps aggregated
    (``outlier_neighbors``); ``outlier_min_neighbors`` overrides it. The count is exact; ``outlier_search`` only picks how
    it is found: ``"spherical"`` (a sort by spherical rows, a pass over sort-order neighbours and a
    bounded exact search, numba loops or numpy) or ``"open3d"`` (open3d's kNN: the reference and the
    benchmarks' baseline). Both give the same points (pipelines/lidar/denoise.py says how;
    benchmarks/bench_lidar.py measures it).

    Mirror ghosts (a return reflected off wet asphalt or glass, placed along the original ray beyond
    the reflector: below the road) go as ``below_ground``: a point lower than ``ground_z`` in its own
    sweep's ego frame by more than ``ghost_margin + ghost_slope * rho`` (``rho`` its horizontal distance
    there), which leaves room for the road falling away and for ditches.
    """

    nsweeps: int = 10  # the keyframe and the 9 sweeps before it
    sensor: LidarSensor = field(default_factory=hdl32e)  # what the files come from (pipelines/lidar/sensor.py)
    point_columns: int = 5  # float32 per point in the files: nuScenes 5 (x y z intensity ring), KITTI 4
    check_files: bool = True  # refuse a file whose columns are not the sensor's (ring, intensity range)
    intensity_scale: float = 1.0  # to the cache's 0..255 intensity (KITTI's remission is 0..1: 255)
    pc_range: Range6 = nuscenes_occ_grid().pc_range  # keyframe lidar frame; points outside are dropped
    ego_box_min: Vec3 = NUSCENES_EGO_BOX_MIN  # ego frame of the sweep the point came from
    ego_box_max: Vec3 = NUSCENES_EGO_BOX_MAX
    ego_box_margin: float = 0.1  # grows the box, but raises its bottom (see screen.ego_box)
    ground_z: float = 0.0  # the road's height in the ego frame (nuScenes: 0; KITTI's velodyne frame: -1.73)
    ghost_margin: float = 1.0  # a point this far below the road (and ghost_slope * rho more) is a mirror ghost
    ghost_slope: float = 0.1
    min_range: float = 1.0  # from the sensor of the point's own sweep (the devkit's remove_close is 1 m)
    outlier_min_neighbors: Optional[int] = None  # None: ``outlier_neighbors``, from the sweeps aggregated
    outlier_radius: float = 0.05
    outlier_radius_per_m: Optional[float] = None  # None: the sensor's ``outlier_slope``
    outlier_beam_factor: float = 1.5  # the slope in beam steps (see outlier_slope)
    outlier_spread: float = 0.035  # the slope's floor: range spread of returns from rough ground and leaves
    outlier_search: str = "spherical"  # or "open3d"; the same decisions, found faster or slower

    def __post_init__(self) -> None:
        checks = [
            (self.nsweeps >= 1, f"nsweeps must be >= 1, got {self.nsweeps}"),
            (self.point_columns >= 4, f"point_columns must be >= 4 (x, y, z, intensity), got {self.point_columns}"),
            (
                not self.check_files or self.point_columns == self.sensor.columns,
                f"point_columns {self.point_columns} is not the {self.sensor.name}'s {self.sensor.columns}",
            ),
            (
                all(lo < hi for lo, hi in zip(self.ego_box_min, self.ego_box_max)),
                f"ego_box_min {self.ego_box_min} must be below ego_box_max {self.ego_box_max}",
            ),
            (
                0 <= 2 * self.ego_box_margin < self.ego_box_max[2] - self.ego_box_min[2],
                f"ego_box_margin must be >= 0 and below half the box height, got {self.ego_box_margin}",
            ),
            (self.ghost_margin >= 0 and self.ghost_slope >= 0, "ghost_margin and ghost_slope must be >= 0"),
            (self.min_range >= 0, f"min_range must be >= 0, got {self.min_range}"),
            (
                self.outlier_min_neighbors is None or self.outlier_min_neighbors >= 0,
                f"outlier_min_neighbors must be >= 0, got {self.outlier_min_neighbors}",
            ),
            (self.outlier_radius > 0, f"outlier_radius must be > 0, got {self.outlier_radius}"),
            (
                self.outlier_radius_per_m is None or self.outlier_radius_per_m >= 0,
                f"outlier_radius_per_m must be >= 0, got {self.outlier_radius_per_m}",
            ),
            (
                self.outlier_beam_factor >= 0 and self.outlier_spread >= 0,
                "outlier_beam_factor and outlier_spread must be >= 0",
            ),
            (
                self.outlier_search in OUTLIER_SEARCHES,
                f"outlier_search must be one of {', '.join(OUTLIER_SEARCHES)}, got {self.outlier_search!r}",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"LidarConfig: {message}")

    @property
    def outlier_neighbors(self) -> int:
        """How many other points a real return has within r(d): ``outlier_min_neighbors`` when set, else
        1 for a single sweep, one more for every 3 sweeps added (10 sweeps: 4). One sweep gives a sparse
        return one neighbour at least (the next firing of its beam, or the next beam); every sweep added
        sees the surface again, while clutter from rain and dust stays where it was drawn, except near
        the sensor, where 10 sweeps' clutter crowds: a count that grows with the sweeps keeps that out
        (measured by benchmarks/bench_lidar.py on the synthetic world's realistic noise)."""
        if self.outlier_min_neighbors is not None:
            return int(self.outlier_min_neighbors)
        return 1 + (self.nsweeps - 1) // 3

    @property
    def outlier_slope(self) -> float:
        """r(d) / d: ``outlier_radius_per_m`` when set, else the larger of ``outlier_beam_factor`` beam
        steps (a return whose ring neighbours are missing, a sparse upper beam on a facade, keeps the
        next beam's returns: 1.5 x 1.33 degrees on the HDL-32E, 0.035 d) and ``outlier_spread`` (the
        range spread of returns from grazed rough ground and leaves: measured on SemanticKITTI's
        labelled scans, 99.5% of the real returns beyond 30 m have another within 0.03 d).
        Aggregating sweeps only adds neighbours (a sweep's returns fill the gaps of another's), so the
        single sweep's slope serves every sweep count."""
        if self.outlier_radius_per_m is not None:
            return float(self.outlier_radius_per_m)
        return max(self.outlier_beam_factor * self.sensor.beam_step_rad, self.outlier_spread)
