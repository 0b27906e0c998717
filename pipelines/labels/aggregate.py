"""One scene's lidar, split into the static scene (global frame) and its objects (each in its box frame).

Per lidar file: the points closer than ``min_range`` to the sensor and the ego vehicle's own returns
are dropped; the rest go to the global frame through the file's calibration and ego pose; the points in
a (grown) box of that instant (`boxes.boxes_at`, interpolated for sweeps) go to that box's instance, in
the box's frame, the others to the static scene. A keyframe's static points also carry their lidarseg
class (the 32-to-16 merge) for the semantics; object points take their box's class.

Spurious returns (rain, dust, reflections) are single points that the next sweep does not repeat; on
the static cloud a cell of ``noise_cell`` is kept only when the returns in it come from at least
``noise_min_frames`` lidar files (a surface is seen again by the next sweep, 0.05 s later).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from tacocc.errors import DataError

from ..lidar import LidarConfig, read_pcd_bin
from ..lidar.screen import ego_box
from .boxes import SceneAnnotations, boxes_at, points_in_boxes, to_box_frame
from .config import LabelConfig
from .scene_reader import LidarFrame

Skip = Callable[[str, str], None]  # (token or path, reason)


@dataclass
class SceneClouds:
    """The aggregated points of one scene."""

    static: np.ndarray  # (P, 3) float64 global frame
    static_frame: np.ndarray  # (P,) int32: the lidar file each came from (index into `origins`)
    origins: np.ndarray  # (F, 3) global sensor position of every lidar file
    labelled: np.ndarray  # (L, 3) float64 global: keyframes' static points with lidarseg
    labelled_class: np.ndarray  # (L,) uint8 occupancy class (0: noise / ignored categories)
    objects: Dict[int, np.ndarray]  # instance -> (M, 3) float64 in its box frame, over all files
    keyframe_ok: Dict[int, bool]  # frame index -> whether the keyframe's lidarseg was usable


def select_frames(frames: Sequence[LidarFrame], sweeps: Optional[int]) -> List[int]:
    """Indices of the files to aggregate: every keyframe and, between two keyframes, ``sweeps`` of the
    sweeps there spread evenly (None: all of them; 0: keyframes only)."""
    keep: List[int] = []
    gap: List[int] = []
    for i, f in enumerate(frames):
        if not f.is_key_frame:
            gap.append(i)
            continue
        if sweeps is None or sweeps >= len(gap):
            keep += gap
        elif sweeps > 0:
            pick = np.round(np.linspace(0, len(gap) - 1, sweeps)).astype(int) if sweeps > 1 else [len(gap) // 2]
            keep += [gap[j] for j in sorted(set(int(p) for p in pick))]
        keep.append(i)
        gap = []
    return keep


def ego_filter(xyz: np.ndarray, sensor_to_ego: np.ndarray, cfg: LabelConfig) -> np.ndarray:
    """(N,) bool: sensor-frame points farther than ``min_range`` from the sensor and outside the ego body."""
    lo, hi = ego_box(LidarConfig(ego_box_margin=cfg.ego_margin))
    ego = xyz @ sensor_to_ego[:3, :3].T + sensor_to_ego[:3, 3]
    body = np.all((ego >= lo) & (ego <= hi), axis=1)
    near = np.einsum("ij,ij->i", xyz, xyz) < cfg.min_range**2
    return ~(body | near)


def read_lidarseg(path: str, num_points: int, lut: np.ndarray, token: str) -> np.ndarray:
    """A keyframe's lidarseg file -> (N,) uint8 occupancy classes; DataError naming the file when it is
    missing, has another length than the lidar file, or holds an index no category has."""
    from pathlib import Path

    p = Path(path) if path else None
    if p is None or not p.is_file():
        raise DataError(
            path or "lidarseg.json",
            "no lidarseg labels for this keyframe" if p is None else "lidarseg file not found",
            token,
        )
    raw = np.fromfile(p, dtype=np.uint8)
    if len(raw) != num_points:
        raise DataError(p, f"{len(raw)} labels for {num_points} lidar points", token)
    cls = lut[raw]
    if (cls == 255).any():
        raise DataError(p, f"lidarseg index {int(raw[cls == 255][0])} is not a category of category.json", token)
    return cls


def aggregate_scene(
    frames: Sequence[LidarFrame], ann: SceneAnnotations, lut: np.ndarray, cfg: LabelConfig, skip: Optional[Skip] = None
) -> SceneClouds:
    """Read and split every selected lidar file of a scene (see the module docstring). Bad input raises a
    DataError naming the file (and the sample); with ``skip`` given, a bad file is left out and reported
    through ``skip(sample token, reason)``, and a keyframe whose lidar or lidarseg is bad is marked in
    ``keyframe_ok`` (its points still count as unlabelled scene when only its lidarseg is bad)."""
    chosen = select_frames(frames, cfg.sweeps)
    static, static_frame, labelled, labelled_cls = [], [], [], []
    objects: Dict[int, List[np.ndarray]] = {}
    origins = np.zeros((len(frames), 3))
    keyframe_ok: Dict[int, bool] = {}
    for i in chosen:
        f = frames[i]
        l2g = f.ego_to_global @ f.sensor_to_ego
        origins[i] = l2g[:3, 3]
        try:
            raw = read_pcd_bin(f.path, f.sample_token)
        except DataError as exc:
            if skip is None:
                raise
            skip(f.sample_token, str(exc))
            keyframe_ok[i] = False
            continue
        cls = None
        if f.is_key_frame:
            try:
                cls = read_lidarseg(f.lidarseg_path, len(raw), lut, f.sample_token)
            except DataError as exc:
                if skip is None:
                    raise
                skip(f.sample_token, str(exc))
            keyframe_ok[i] = cls is not None
        xyz = raw[:, :3].astype(np.float64)
        keep = ego_filter(xyz, f.sensor_to_ego, cfg)
        pts = xyz[keep] @ l2g[:3, :3].T + l2g[:3, 3]
        boxes = boxes_at(ann, f.sample_index, f.timestamp, f.is_key_frame)
        owner = points_in_boxes(pts, boxes, cfg.box_scale, cfg.box_drop)
        free = owner < 0
        static.append(pts[free])
        static_frame.append(np.full(int(free.sum()), i, np.int32))
        if cls is not None:
            labelled.append(pts[free])
            labelled_cls.append(cls[keep][free])
        for k in np.unique(owner[~free]):
            inst = int(boxes.instance[k])
            objects.setdefault(inst, []).append(to_box_frame(pts[owner == k], boxes.center[k], boxes.rotation[k]))
    if not static:
        raise DataError(frames[0].path if frames else None, "no readable lidar file in the scene")
    return SceneClouds(
        np.concatenate(static),
        np.concatenate(static_frame),
        origins,
        np.concatenate(labelled) if labelled else np.zeros((0, 3)),
        np.concatenate(labelled_cls) if labelled_cls else np.zeros(0, np.uint8),
        {k: np.concatenate(v) for k, v in sorted(objects.items())},
        keyframe_ok,
    )


def cell_keys(points: np.ndarray, cell: float) -> Tuple[np.ndarray, np.ndarray]:
    """(N, 3) -> (N,) int64 keys of the cells of size ``cell`` (and the (3,) int64 cell of the minimum),
    packed 21 bits per axis."""
    idx = np.floor(points / cell).astype(np.int64)
    lo = idx.min(axis=0) if len(idx) else np.zeros(3, np.int64)
    idx -= lo
    if len(idx) and idx.max() >= 1 << 21:
        raise ValueError(f"a scene more than {(1 << 21) * cell:.0f} m across at cell {cell} m")
    return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2], lo


def repeated_cells(points: np.ndarray, frame: np.ndarray, cell: float, min_frames: int) -> np.ndarray:
    """(N,) bool: points whose cell of size ``cell`` holds returns of at least ``min_frames`` lidar files.
    ``frame`` must be sorted (each file's points contiguous, as `aggregate_scene` stacks them)."""
    if min_frames <= 1 or not len(points):
        return np.ones(len(points), bool)
    keys, _ = cell_keys(points, cell)
    bounds = np.r_[0, np.flatnonzero(np.diff(frame)) + 1, len(frame)]
    per_file = [np.unique(keys[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
    cells, files_per_cell = np.unique(np.concatenate(per_file), return_counts=True)
    seen = cells[files_per_cell >= min_frames]
    pos = np.minimum(np.searchsorted(seen, keys), max(len(seen) - 1, 0))
    return (seen[pos] == keys) if len(seen) else np.zeros(len(points), bool)


def thin(
    points: np.ndarray, cell: float, extra: Optional[np.ndarray] = None
) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """One point per cell of size ``cell``: the mean of the cell's points (and ``extra`` of the cell's
    first point), cells in key order."""
    if not len(points):
        return points, extra
    keys, _ = cell_keys(points, cell)
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    counts = np.bincount(inverse, minlength=len(uniq)).astype(np.float64)
    means = (
        np.stack([np.bincount(inverse, points[:, a], minlength=len(uniq)) for a in range(3)], axis=1) / counts[:, None]
    )
    return means, None if extra is None else extra[first]
