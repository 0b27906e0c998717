"""Conditional filtering of aggregated lidar sweeps (the paper's "denoise raw lidar point clouds").

A point is dropped for the first of these reasons that holds (``REASONS``, in order):

1. ``non_finite``: a NaN or inf coordinate.
2. ``too_close``: within ``cfg.min_range`` of the sensor of its own sweep.
3. ``ego``: inside the vehicle's body box (``ego_box``) in the ego frame *of its own sweep*. With
   ego-motion compensation a sweep's returns from the vehicle's roof are carried to where the vehicle
   was then, behind the keyframe's box, so testing the keyframe's box would miss them.
4. ``out_of_range``: outside the grid's half-open range ``[lower, upper)`` in the keyframe lidar frame
   (the same test as ``GridSpec.contains_points`` and ``voxelize``).
5. ``outlier``: an isolated return (rain, dust, a multipath echo): fewer than
   ``cfg.outlier_min_neighbors`` other points within ``r(d) = max(outlier_radius, outlier_radius_per_m * d)``,
   ``d`` the distance from the keyframe sensor.

Why a radius that grows with range: the beams diverge, so real returns on a surface are spaced
proportionally to their range (about 0.006 d between azimuth steps and 0.023 d between rings on a
32-beam sensor) while spurious returns are isolated at every range. A fixed radius either keeps the
near-range noise or drops the sparse far surfaces; open3d's ``remove_statistical_outlier`` compares each
point's mean neighbour distance with the whole cloud's mean and std, the same problem, and its
``remove_radius_outlier`` takes one radius and collects every neighbour (dozens per point in the dense
near field, where 10 sweeps overlap). So the test is written as a k-nearest-neighbour one, exact for
every radius: fewer than k others lie within r(d) exactly when the k-th nearest other point is farther
than r(d). One open3d kNN search (``open3d.core.nns``) answers it for all points; points that share a
small cell with k others are known not isolated and skip the search. Neighbours are searched among the
points that survive steps 1-3 and lie within the range grown by the largest radius, so points at the
grid's border keep their outside neighbours.

Threads: open3d's search runs in parallel; nothing here makes a large BLAS call (see ``apply_transform``),
so the two thread pools never both spin (on 2 cores they fight, DESIGN.md). Keep
``OPENBLAS_NUM_THREADS=1`` in workers anyway.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Dict, Optional, Tuple

import numpy as np

from pipelines.open3d_import import import_open3d
from tacocc.geometry import invert_transform

if TYPE_CHECKING:  # pipelines.lidar imports this module (its denoise wraps denoise_points)
    from pipelines.lidar import LidarConfig

_BAND_RATIO = 1.25  # range bands of the crowded-cell shortcut; a speed knob only
REASONS = ("non_finite", "too_close", "ego", "out_of_range", "outlier")
KEPT = 0  # reason code of a kept point; reason i + 1 is REASONS[i]


@dataclass(frozen=True)
class DenoiseResult:
    """``keep`` (N,) bool; ``reason`` (N,) uint8: 0 kept, else ``1 + REASONS.index(why)``."""

    keep: np.ndarray
    reason: np.ndarray

    @property
    def counts(self) -> Dict[str, int]:
        """Points dropped per reason, and ``kept``."""
        hist = np.bincount(self.reason, minlength=len(REASONS) + 1)
        out = {name: int(hist[i + 1]) for i, name in enumerate(REASONS)}
        out["kept"] = int(hist[KEPT])
        return out


def apply_transform(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """(4, 4) transform on (N, >=3) points -> (N, 3) float64.

    Written as three scaled columns rather than ``xyz @ R.T``: the matrix product goes through BLAS,
    whose threads fight open3d's on 2 cores (DESIGN.md), and for 3 columns it is about as fast (measured).
    """
    T = np.asarray(T, dtype=np.float64)
    x, y, z = (np.asarray(xyz[:, a], dtype=np.float64) for a in range(3))
    return np.stack([T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3] for r in range(3)], axis=1)


def ego_box(cfg: LidarConfig) -> Tuple[np.ndarray, np.ndarray]:
    """The box (lo, hi) in the ego frame whose points are the vehicle's own returns: the body box grown by
    ``ego_box_margin`` sideways, forwards, backwards and upwards, but with its bottom *raised* by it, so
    that returns from the ground beside the vehicle (z = 0 in the nuScenes ego frame) stay."""
    m = cfg.ego_box_margin
    lo = np.asarray(cfg.ego_box_min, dtype=np.float64) - np.array([m, m, -m])
    hi = np.asarray(cfg.ego_box_max, dtype=np.float64) + m
    return lo, hi


def _per_file(transforms: np.ndarray, num_files: int, name: str) -> np.ndarray:
    T = np.asarray(transforms, dtype=np.float64)
    if T.shape == (4, 4):
        T = np.broadcast_to(T, (num_files, 4, 4))
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) < num_files:
        raise ValueError(f"denoise_points: {name} must be (4, 4) or ({num_files}, 4, 4), got {np.shape(transforms)}")
    return T


def denoise_points(points: np.ndarray, cfg: LidarConfig, *, lidar_to_ego: np.ndarray,
                   sweep_to_keyframe: Optional[np.ndarray] = None, source_file: Optional[np.ndarray] = None) -> DenoiseResult:
    """Which of (N, >=3) points in the keyframe lidar frame to keep, and why the others go.

    ``lidar_to_ego`` (4, 4) or (F, 4, 4): each sweep's calibration (sensor -> ego). ``sweep_to_keyframe``
    (F, 4, 4): each sweep's sensor frame -> the keyframe's (None: the points are one sweep in its own
    frame). ``source_file`` (N,): the sweep of each point (None: all sweep 0). ``pipelines.lidar.denoise``
    passes all three from an ``AggregatedSweeps``.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"denoise_points: points must have shape (N, >=3), got {pts.shape}")
    n = len(pts)
    files = np.zeros(n, np.int64) if source_file is None else np.asarray(source_file, dtype=np.int64)
    if files.shape != (n,) or (n and files.min() < 0):
        raise ValueError(f"denoise_points: source_file must be ({n},) non-negative ints, got shape {files.shape}")
    num_files = int(files.max()) + 1 if n else 1
    to_key = _per_file(np.eye(4) if sweep_to_keyframe is None else sweep_to_keyframe, num_files, "sweep_to_keyframe")
    calib = _per_file(lidar_to_ego, num_files, "lidar_to_ego")

    reason = np.zeros(n, np.uint8)

    def drop(mask: np.ndarray, why: str) -> None:
        reason[(reason == KEPT) & mask] = 1 + REASONS.index(why)

    xyz = pts[:, :3].astype(np.float64)
    drop(~np.all(np.isfinite(xyz), axis=1), "non_finite")
    xyz = np.where(np.isfinite(xyz), xyz, 0.0)  # dropped already; keeps the arithmetic below quiet

    # Each sweep's returns are tested in that sweep's own sensor and ego frames.
    close = np.zeros(n, bool)
    on_ego = np.zeros(n, bool)
    lo, hi = ego_box(cfg)
    for f in range(num_files):
        rows = np.flatnonzero(files == f)
        own = apply_transform(invert_transform(to_key[f]), xyz[rows])
        close[rows] = np.einsum("ij,ij->i", own, own) < cfg.min_range ** 2
        ego = apply_transform(calib[f], own)
        on_ego[rows] = np.all((ego >= lo) & (ego <= hi), axis=1)
    drop(close, "too_close")
    drop(on_ego, "ego")

    lower, upper = np.asarray(cfg.pc_range[:3]), np.asarray(cfg.pc_range[3:])
    drop(~np.all((xyz >= lower) & (xyz < upper), axis=1), "out_of_range")

    if cfg.outlier_min_neighbors > 0:
        dist = np.sqrt(np.einsum("ij,ij->i", xyz, xyz))
        corners = np.stack(np.meshgrid(*zip(lower, upper), indexing="ij"), axis=-1).reshape(-1, 3)
        r_max = float(_radius(cfg, np.linalg.norm(corners, axis=1).max()))
        # Neighbour candidates: survivors of steps 1-3 inside the range grown by the largest radius.
        near_grid = np.all((xyz >= lower - r_max) & (xyz < upper + r_max), axis=1)
        candidates = np.flatnonzero(((reason == KEPT) | (reason == 1 + REASONS.index("out_of_range"))) & near_grid)
        isolated = np.zeros(n, bool)
        isolated[candidates] = _isolated(xyz[candidates], dist[candidates], reason[candidates] == KEPT, cfg)
        drop(isolated, "outlier")
    return DenoiseResult(reason == KEPT, reason)


def _radius(cfg: LidarConfig, d: np.ndarray) -> np.ndarray:
    """The neighbour radius at range ``d``: ``max(outlier_radius, outlier_radius_per_m * d)``."""
    return np.maximum(cfg.outlier_radius, cfg.outlier_radius_per_m * np.asarray(d, dtype=np.float64))


def _crowded(xyz: np.ndarray, dist: np.ndarray, k: int, cfg: LidarConfig) -> np.ndarray:
    """(M,) bool: points that share a small cell with at least ``k`` others, so are surely not isolated.

    Cells are cubes of side r(e) / sqrt(3) (shrunk a hair against rounding), ``e`` the near edge of the
    point's range band (edges grow by ``_BAND_RATIO``): two points in one cell are then within
    r(e) <= r(d) of each other. Dense near-field clouds are mostly crowded, which spares the search.
    """
    d0 = cfg.outlier_radius / cfg.outlier_radius_per_m if cfg.outlier_radius_per_m > 0 else np.inf
    band = np.floor(np.log(np.maximum(dist, d0) / d0) / np.log(_BAND_RATIO)) if np.isfinite(d0) else np.zeros(len(dist))
    side = 0.999 * _radius(cfg, d0 * _BAND_RATIO ** band) / np.sqrt(3.0)
    cells = np.concatenate([band[:, None], np.floor(xyz / side[:, None])], axis=1).astype(np.int64)
    lo = cells.min(axis=0)
    span = cells.max(axis=0) - lo + 1
    c = cells - lo
    keys = ((c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2]) * span[3] + c[:, 3]
    _, cell_of, size = np.unique(keys, return_inverse=True, return_counts=True)
    return size[cell_of] > k


def _isolated(xyz: np.ndarray, dist: np.ndarray, decide: np.ndarray, cfg: LidarConfig) -> np.ndarray:
    """(M, 3) candidates, their ranges, and which of them to decide for -> (M,) bool: isolated, i.e.
    fewer than ``outlier_min_neighbors`` other candidates within ``r(d)``.

    The k-th nearest other candidate (open3d's exact kNN, with the query itself among the k + 1 found)
    is farther than r(d) exactly when fewer than k others lie within r(d), so one search serves every
    radius. Only points not already ``_crowded`` are queried.
    """
    k = cfg.outlier_min_neighbors
    out = np.zeros(len(xyz), bool)
    query = np.flatnonzero(decide)
    if len(query) == 0:
        return out
    if len(xyz) <= k:  # too few candidates for anyone to have k others
        out[query] = True
        return out
    query = query[~_crowded(xyz, dist, k, cfg)[query]]
    if len(query) == 0:
        return out
    o3d = import_open3d()
    data = o3d.core.Tensor(np.ascontiguousarray(xyz, dtype=np.float32))
    search = o3d.core.nns.NearestNeighborSearch(data)
    search.knn_index()
    _, d2 = search.knn_search(o3d.core.Tensor(np.ascontiguousarray(xyz[query], dtype=np.float32)), k + 1)
    kth = d2.numpy()[:, k].astype(np.float64)
    out[query] = kth > _radius(cfg, dist[query]) ** 2
    return out
