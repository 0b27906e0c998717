"""Lidar prep for `tacocc-prep nuscenes`: read `.pcd.bin` files, aggregate sweeps, voxelize.

The model's lidar branch takes the keyframe plus the 9 sweeps before it (``nsweeps=10``), aggregated
into the keyframe's LIDAR_TOP frame with ego-motion compensation and a time-lag feature, then cleaned
(``denoise``) and voxelized into a lidar grid finer than the 0.5 m label grid.

- ``read_pcd_bin``: a nuScenes lidar file -> (N, 5) float32 x, y, z, intensity, ring, with the checks the
  devkit skips (it reshapes any byte count into 5 columns and misreads a 4-column file silently).
- ``aggregate_sweeps``: the maths of the devkit's ``LidarPointCloud.from_file_multisweep`` (sweep sensor
  -> ego at the sweep's pose -> global -> ego at the keyframe's pose -> keyframe sensor; time lag =
  keyframe time - sweep time in seconds), without its silent ``remove_close``, and keeping for every
  point the file and row it came from so that ground truth (or lidarseg) can be looked up.
  ``aggregate_refs`` does the same from plain file references (what prep's worker processes get).
- ``denoise``: the conditional filtering of pipelines/lidar_denoise.py on an ``AggregatedSweeps``.
- ``voxelize``: points -> the occupied voxels of the lidar grid with the mean of at most
  ``max_points_per_voxel`` points each, vectorised.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional, Protocol, Sequence, Tuple

import numpy as np

from tacocc.errors import DataError, PathLike
from tacocc.geometry import invert_transform, pose_matrix
from tacocc.grid import GridSpec, Range6, Vec3, nuscenes_occ_grid

from . import lidar_kernels
from .lidar_denoise import OUTLIER_SEARCHES, REASONS, DenoiseResult, denoise_points, sorted_order
from .lidar_sensor import LidarSensor, check_columns, hdl32e

__all__ = [
    "LidarConfig",
    "LidarSensor",
    "read_pcd_bin",
    "LidarFileRef",
    "AggregatedSweeps",
    "aggregate_refs",
    "aggregate_sweeps",
    "denoise",
    "DenoiseResult",
    "REASONS",
    "LidarVoxels",
    "voxelize",
    "NUSCENES_EGO_BOX_MIN",
    "NUSCENES_EGO_BOX_MAX",
]

LIDAR_CHANNEL = "LIDAR_TOP"
PCD_COLUMNS = 5  # x, y, z, intensity, ring index
POINT_FEATURES = ("x", "y", "z", "intensity", "time_lag")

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
    """How sweeps are aggregated, cleaned and voxelized. All lengths in metres.

    Outlier removal drops a point when fewer than ``outlier_neighbors`` other points lie within
    ``r(d) = max(outlier_radius, outlier_slope * d)`` of it, ``d`` its distance from the keyframe
    sensor. Real returns thin out with range (the beams diverge), spurious ones are isolated at any
    range. The slope comes from the sensor (``outlier_slope``): neighbouring returns on a surface lie
    one azimuth step or one beam apart, farther where the beam grazes rough ground or meets scattered
    leaves; ``outlier_radius_per_m`` overrides it. The count comes from the sweeps aggregated
    (``outlier_neighbors``); ``outlier_min_neighbors`` overrides it. The count is exact; ``outlier_search`` only picks how
    it is found: ``"spherical"`` (a sort by spherical rows, a pass over sort-order neighbours and a
    bounded exact search, numba loops or numpy) or ``"open3d"`` (open3d's kNN: the reference and the
    benchmarks' baseline). Both give the same points (pipelines/lidar_denoise.py says how;
    benchmarks/bench_lidar.py measures it).

    Mirror ghosts (a return reflected off wet asphalt or glass, placed along the original ray beyond
    the reflector: below the road) go as ``below_ground``: a point lower than ``ground_z`` in its own
    sweep's ego frame by more than ``ghost_margin + ghost_slope * rho`` (``rho`` its horizontal distance
    there), which leaves room for the road falling away and for ditches.
    """

    nsweeps: int = 10  # the keyframe and the 9 sweeps before it
    sensor: LidarSensor = field(default_factory=hdl32e)  # what the files come from (pipelines/lidar_sensor.py)
    point_columns: int = 5  # float32 per point in the files: nuScenes 5 (x y z intensity ring), KITTI 4
    check_files: bool = True  # refuse a file whose columns are not the sensor's (ring, intensity range)
    intensity_scale: float = 1.0  # to the cache's 0..255 intensity (KITTI's remission is 0..1: 255)
    pc_range: Range6 = nuscenes_occ_grid().pc_range  # keyframe lidar frame; points outside are dropped
    ego_box_min: Vec3 = NUSCENES_EGO_BOX_MIN  # ego frame of the sweep the point came from
    ego_box_max: Vec3 = NUSCENES_EGO_BOX_MAX
    ego_box_margin: float = 0.1  # grows the box, but raises its bottom (see lidar_denoise.ego_box)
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
    voxel_size: Vec3 = (0.1, 0.1, 0.1)  # the lidar grid (OpenOccupancy / Co-Occ use 0.1 m, 10 points)
    max_points_per_voxel: int = 10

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
            (self.max_points_per_voxel >= 1, f"max_points_per_voxel must be >= 1, got {self.max_points_per_voxel}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"LidarConfig: {message}")
        self.lidar_grid  # raises when the range is not a whole number of voxels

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

    @property
    def lidar_grid(self) -> GridSpec:
        """The voxel grid ``voxelize`` writes into (1000 x 1000 x 80 by default)."""
        return GridSpec(self.pc_range, self.voxel_size)


# --- reading ----------------------------------------------------------------------------------------
def read_pcd_bin(
    path: PathLike, token: Optional[str] = None, columns: int = PCD_COLUMNS, sensor: Optional[LidarSensor] = None
) -> np.ndarray:
    """A nuScenes ``.pcd.bin`` -> (N, 5) float32 x, y, z, intensity, ring (``columns=4``: a KITTI
    velodyne ``.bin``, x, y, z, remission).

    Raises ``DataError(path, ..., token)`` when the file is missing, empty, or its size is not a multiple
    of ``columns`` float32 (20 bytes for nuScenes): a truncated file or one with another column count,
    which the devkit's ``reshape((-1, 5))`` would misread without a word. With ``sensor``, also when the
    columns are not that sensor's (``tacocc_prep.lidar_sensor.check_columns``): a 4-column file of a size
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


# --- aggregation ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LidarFileRef:
    """One lidar file and where its sensor was (tacocc_prep.nuscenes_reader.SweepRef has the same fields)."""

    path: str
    timestamp: int  # microseconds
    sensor_to_ego: np.ndarray  # (4, 4) the calibration
    ego_to_global: np.ndarray  # (4, 4) the ego pose at the file's timestamp


class _FileRefLike(Protocol):
    path: str
    timestamp: int
    sensor_to_ego: np.ndarray
    ego_to_global: np.ndarray


@dataclass(frozen=True)
class AggregatedSweeps:
    """The keyframe and its previous sweeps in the keyframe's LIDAR_TOP frame.

    ``points`` (N, 5) float32 x, y, z, intensity, time_lag (seconds, keyframe time - sweep time, so 0 for
    the keyframe's points); ``source_file`` (N,) int32 index into ``files``; ``source_index`` (N,) int32 row
    of the point in that file. Per file f (keyframe first, then older sweeps): ``files[f]`` its path (the
    sample_data filename, relative to the dataroot, from ``aggregate_sweeps``), ``time_lags[f]``,
    ``sweep_to_keyframe[f]`` (4, 4) its sensor frame -> the keyframe's sensor frame, and
    ``lidar_to_ego[f]`` (4, 4) its calibration (sensor -> ego).
    """

    sample_token: str
    points: np.ndarray
    source_file: np.ndarray
    source_index: np.ndarray
    files: Tuple[str, ...]
    time_lags: np.ndarray  # (F,) float64
    sweep_to_keyframe: np.ndarray  # (F, 4, 4) float64
    lidar_to_ego: np.ndarray  # (F, 4, 4) float64


def aggregate_refs(
    refs: Sequence[_FileRefLike], sample_token: str, cfg: LidarConfig = LidarConfig()
) -> AggregatedSweeps:
    """The first ``cfg.nsweeps`` of ``refs`` (the keyframe first, then earlier sweeps, newest first) in the
    keyframe's sensor frame: sweep sensor -> ego -> global at the sweep's pose -> the keyframe's ego ->
    the keyframe's sensor, as the devkit's ``from_file_multisweep``. Files are read with ``read_pcd_bin``
    (errors name the file and ``sample_token``). No point is dropped here."""
    refs = list(refs)[: cfg.nsweeps]
    if not refs:
        raise DataError(None, "no lidar file to aggregate", sample_token)
    key = refs[0]
    key_from_global = invert_transform(np.asarray(key.ego_to_global) @ np.asarray(key.sensor_to_ego))
    sensor = cfg.sensor if cfg.check_files else None
    # the compiled loop checks the columns in the pass that moves them; numpy checks on reading
    raws = [
        read_pcd_bin(ref.path, sample_token, cfg.point_columns, None if lidar_kernels.AVAILABLE else sensor)
        for ref in refs
    ]
    sizes = np.array([len(raw) for raw in raws], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    points = np.empty((int(starts[-1]), 5), dtype=np.float32)  # filled in place: no per-file blocks to join
    lags, to_key = [], []
    for f, (ref, raw) in enumerate(zip(refs, raws)):
        key_from_sweep = key_from_global @ np.asarray(ref.ego_to_global) @ np.asarray(ref.sensor_to_ego)
        lag = (int(key.timestamp) - int(ref.timestamp)) * 1e-6
        block = points[starts[f] : starts[f + 1]]
        if lidar_kernels.AVAILABLE:
            bad = lidar_kernels.sweep_into(key_from_sweep, raw, block, cfg.intensity_scale, lag, sensor)
            if bad >= 0:  # the same message as the numpy check's, from the offending row
                check_columns(raw[bad : bad + 1], sensor, Path(ref.path), sample_token, first=bad)
        else:
            _transform_into(key_from_sweep, raw, block)
            block[:, 3] = raw[:, 3] if cfg.intensity_scale == 1.0 else raw[:, 3] * np.float32(cfg.intensity_scale)
            block[:, 4] = lag
        lags.append(lag)
        to_key.append(key_from_sweep)
    return AggregatedSweeps(
        sample_token=sample_token,
        points=points,
        source_file=np.repeat(np.arange(len(refs), dtype=np.int32), sizes),
        source_index=(np.arange(len(points), dtype=np.int64) - np.repeat(starts[:-1], sizes)).astype(np.int32),
        files=tuple(str(r.path) for r in refs),
        time_lags=np.asarray(lags, dtype=np.float64),
        sweep_to_keyframe=np.stack(to_key),
        lidar_to_ego=np.stack([np.asarray(r.sensor_to_ego, dtype=np.float64) for r in refs]),
    )


def _transform_into(T: np.ndarray, raw: np.ndarray, out: np.ndarray) -> None:
    """``out[:, :3] = apply_transform(T, raw)`` column by column, without the (N, 3) float64 temporary (the
    same float64 arithmetic, so the same float32 results)."""
    x, y, z = (raw[:, a].astype(np.float64) for a in range(3))
    for r in range(3):
        out[:, r] = T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3]


def aggregate_sweeps(nusc: Any, sample_token: str, cfg: LidarConfig = LidarConfig()) -> AggregatedSweeps:
    """``aggregate_refs`` over the keyframe of ``sample_token`` and up to ``cfg.nsweeps - 1`` sweeps before
    it, following ``prev`` through the ``nusc.get`` tables (fewer at the start of a scene, as the devkit);
    ``nusc`` is a ``nuscenes.nuscenes.NuScenes``. ``files`` are the sample_data filenames."""
    try:
        sample = nusc.get("sample", sample_token)
    except KeyError:
        raise DataError(None, f"sample token {sample_token!r} is not in the sample table", sample_token) from None
    if LIDAR_CHANNEL not in sample["data"]:
        raise DataError(None, f"sample has no {LIDAR_CHANNEL} data", sample_token)
    records = [nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])]
    while records[-1]["prev"] and len(records) < cfg.nsweeps:
        records.append(nusc.get("sample_data", records[-1]["prev"]))
    refs = [
        LidarFileRef(
            os.path.join(nusc.dataroot, r["filename"]),
            int(r["timestamp"]),
            pose_matrix(nusc.get("calibrated_sensor", r["calibrated_sensor_token"])),
            pose_matrix(nusc.get("ego_pose", r["ego_pose_token"])),
        )
        for r in records
    ]
    return replace(aggregate_refs(refs, sample_token, cfg), files=tuple(r["filename"] for r in records))


def denoise(
    sweeps: AggregatedSweeps, cfg: LidarConfig = LidarConfig(), compiled: Optional[bool] = None
) -> DenoiseResult:
    """Which aggregated points to keep, and why the others go (``tacocc_prep.lidar_denoise``): not finite,
    too close to their sweep's sensor, on the vehicle (in their own sweep's ego frame), outside the grid's
    range, or isolated. ``compiled``: numba loops or numpy (default: numba when it imports); the same result."""
    return denoise_points(
        sweeps.points,
        cfg,
        lidar_to_ego=sweeps.lidar_to_ego,
        sweep_to_keyframe=sweeps.sweep_to_keyframe,
        source_file=sweeps.source_file,
        compiled=compiled,
    )


# --- voxelization -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class LidarVoxels:
    """The occupied voxels of ``grid``, ordered by (x, y, z) index.

    ``coords`` (V, 3) int32 voxel indices; ``counts`` (V,) int32 points averaged into the voxel (at most
    ``max_points_per_voxel``); ``num_points`` (V,) int32 points that fell in it before the cap;
    ``features`` (V, C) float32 the mean of the ``counts`` points' columns (x, y, z, intensity, time_lag).
    """

    coords: np.ndarray
    counts: np.ndarray
    num_points: np.ndarray
    features: np.ndarray
    grid: GridSpec


def voxelize(points: np.ndarray, cfg: LidarConfig = LidarConfig(), compiled: Optional[bool] = None) -> LidarVoxels:
    """(N, C >= 3) points in the keyframe lidar frame -> ``LidarVoxels`` on ``cfg.lidar_grid``.

    Points outside the grid (or not finite) are ignored. A voxel averages its first
    ``cfg.max_points_per_voxel`` points in input order (the keyframe's points come first after
    ``aggregate_sweeps``, so the freshest returns win), as mmdet3d's hard voxelization keeps the first
    ones; the result does not depend on anything but the input. One sort of the linear voxel key with the
    row index packed into its low bits (``lidar_denoise.sorted_order``) groups the voxels and keeps input
    order inside each; sums are float64 ``bincount``s.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"voxelize: points must have shape (N, >=3), got {pts.shape}")
    grid = cfg.lidar_grid
    lower, upper, size, shape = grid.lower, grid.upper, grid.size, grid.shape
    C = pts.shape[1]
    if lidar_kernels.AVAILABLE if compiled is None else compiled:
        keys, rows = lidar_kernels.voxel_keys(pts, lower, upper, size, shape)
        if len(keys) == 0:
            return _no_voxels(C, grid)
        order, keys = sorted_order(keys, True)
        uk, counts, num_points, features = lidar_kernels.voxel_means(keys, rows[order], pts, cfg.max_points_per_voxel)
        return _voxels(uk, counts, num_points, features, grid)
    cols = [pts[:, a].astype(np.float64) for a in range(3)]
    # GridSpec.contains_points' half-open test; NaN compares False, so non-finite points drop out too.
    inside = (cols[0] >= lower[0]) & (cols[0] < upper[0])
    for a in (1, 2):
        inside &= (cols[a] >= lower[a]) & (cols[a] < upper[a])
    rows_in = np.flatnonzero(inside)
    if len(rows_in) == 0:
        return _no_voxels(C, grid)
    every = len(rows_in) == len(pts)  # the usual case after denoise: no gather needed
    keys = np.zeros(len(rows_in), np.int64)
    for a in range(3):
        # GridSpec.world_to_index's arithmetic (the offsets are >= 0 here, so truncation is its floor);
        # clipped because a point a hair below the upper bound may round up to the next index.
        index = ((cols[a] if every else cols[a][rows_in]) - lower[a]) / size[a]
        keys *= shape[a]
        keys += np.minimum(index.astype(np.int64), shape[a] - 1)
    order, keys = sorted_order(keys, False)  # stable: within a voxel, input order is kept
    uk, counts, num_points, features = _voxel_means(keys, rows_in[order], cols, pts, cfg.max_points_per_voxel)
    return _voxels(uk, counts, num_points, features, grid)


def _no_voxels(num_columns: int, grid: GridSpec) -> LidarVoxels:
    empty = np.zeros(0, np.int32)
    return LidarVoxels(np.zeros((0, 3), np.int32), empty, empty.copy(), np.zeros((0, num_columns), np.float32), grid)


def _voxels(
    keys: np.ndarray, counts: np.ndarray, num_points: np.ndarray, features: np.ndarray, grid: GridSpec
) -> LidarVoxels:
    _, Y, Z = grid.shape
    coords = np.stack([keys // (Y * Z), (keys // Z) % Y, keys % Z], axis=1).astype(np.int32)
    return LidarVoxels(coords, counts.astype(np.int32), num_points.astype(np.int32), features, grid)


def _voxel_means(keys: np.ndarray, rows: np.ndarray, cols: list, pts: np.ndarray, max_points: int):
    """numpy twin of ``lidar_kernels.voxel_means``: sorted keys (N,), their input rows (N,), the float64
    x, y, z columns and the points -> (unique keys, counts, num_points, features)."""
    C = pts.shape[1]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    num_points = np.diff(np.r_[starts, len(keys)])
    counts = np.minimum(num_points, max_points)
    voxel_of = np.repeat(np.arange(len(starts)), counts)
    if len(voxel_of) < len(rows):  # drop the points beyond each full voxel's first max_points_per_voxel
        full = np.flatnonzero(num_points > max_points)
        extra = num_points[full] - max_points
        first_extra = np.repeat(starts[full] + max_points - np.cumsum(extra) + extra, extra)
        used = np.ones(len(rows), bool)
        used[first_extra + np.arange(len(first_extra))] = False
        rows = rows[used]
    features = np.empty((len(starts), C), dtype=np.float32)
    for c in range(C):  # bincount sums in float64, in input order, several times faster than np.add.at
        # gathered column by column from contiguous float64 columns: no (N, C) row gather, no strided copy
        column = cols[c] if c < 3 else pts[:, c].astype(np.float64)
        features[:, c] = np.bincount(voxel_of, weights=np.take(column, rows), minlength=len(starts)) / counts
    return keys[starts], counts, num_points, features
