"""Annotated boxes at any lidar timestamp, and which points lie in them.

`boxes_at` is nuscenes-devkit's ``NuScenes.get_boxes`` on arrays: a keyframe (or a sweep of the first
sample) gets its sample's annotations; a sweep between two keyframes gets the annotations of the
sample it belongs to (the next keyframe's), with the centre interpolated linearly and the rotation by
slerp between the previous keyframe's box and that one wherever the instance is annotated in both
(time clamped to the two keyframes, as the devkit does); an instance annotated only in the later
keyframe keeps that box. Boxes are in the global frame; nuScenes' ``size`` is (w, l, h) with the box's
length along its x axis.

`points_in_boxes` assigns each point to the first box that contains it, with SurroundOcc's enlargement
(`grown_extent`: the box's bottom lowered by ``drop`` metres and its sizes times ``scale``, so that object
points near the ground and the box's faces go with the object).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np


@dataclass(frozen=True)
class SceneAnnotations:
    """One scene's ``sample_annotation`` rows as arrays (A annotations, S samples, I instances)."""

    sample_timestamps: np.ndarray  # (S,) int64 microseconds, increasing
    sample: np.ndarray  # (A,) int64: which sample
    instance: np.ndarray  # (A,) int64: which instance, 0..I-1
    center: np.ndarray  # (A, 3) global frame
    wlh: np.ndarray  # (A, 3) width, length, height
    rotation: np.ndarray  # (A, 4) quaternion w, x, y, z
    instance_class: np.ndarray  # (I,) uint8 occupancy class of each instance (0: no class, e.g. an animal)
    instance_token: Tuple[str, ...]  # (I,)

    def __post_init__(self) -> None:
        a = len(self.sample)
        for name in ("instance", "center", "wlh", "rotation"):
            if len(getattr(self, name)) != a:
                raise ValueError(f"SceneAnnotations.{name} has {len(getattr(self, name))} rows, sample has {a}")
        if len(self.instance_class) != len(self.instance_token):
            raise ValueError("SceneAnnotations: instance_class and instance_token differ in length")

    @property
    def num_instances(self) -> int:
        return len(self.instance_token)

    def count(self, sample_index: int) -> int:
        """Annotations of one sample."""
        return int(np.sum(self.sample == sample_index))


@dataclass(frozen=True)
class Boxes:
    """K boxes at one instant, global frame."""

    instance: np.ndarray  # (K,) int64
    center: np.ndarray  # (K, 3)
    wlh: np.ndarray  # (K, 3)
    rotation: np.ndarray  # (K, 3, 3) box -> global

    def __len__(self) -> int:
        return len(self.instance)


def quaternions_to_matrices(q: np.ndarray) -> np.ndarray:
    """(K, 4) quaternions w, x, y, z (normalised here) -> (K, 3, 3) rotation matrices."""
    q = np.asarray(q, np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def slerp(q0: np.ndarray, q1: np.ndarray, amount: float) -> np.ndarray:
    """(K, 4) x (K, 4) -> (K, 4): pyquaternion's ``Quaternion.slerp`` row by row (the shorter arc; a
    normalised linear blend where the two are within acos(0.9995) of each other)."""
    q0 = np.asarray(q0, np.float64) / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = np.asarray(q1, np.float64) / np.linalg.norm(q1, axis=1, keepdims=True)
    amount = float(np.clip(amount, 0.0, 1.0))
    dot = np.sum(q0 * q1, axis=1)
    q0 = np.where(dot[:, None] < 0, -q0, q0)
    dot = np.abs(dot)
    near = dot > 0.9995
    theta0 = np.arccos(np.where(near, 0.0, dot))
    theta = theta0 * amount
    sin0 = np.where(near, 1.0, np.sin(theta0))
    s0 = np.cos(theta) - dot * np.sin(theta) / sin0
    s1 = np.sin(theta) / sin0
    arc = s0[:, None] * q0 + s1[:, None] * q1
    lin = q0 + amount * (q1 - q0)
    lin = lin / np.linalg.norm(lin, axis=1, keepdims=True)
    return np.where(near[:, None], lin, arc)


def boxes_at(ann: SceneAnnotations, sample_index: int, timestamp: int, is_key_frame: bool) -> Boxes:
    """The boxes the devkit's ``get_boxes`` returns for a lidar file of sample ``sample_index`` taken at
    ``timestamp`` (microseconds); see the module docstring."""
    cur = np.flatnonzero(ann.sample == sample_index)
    center, rotation = ann.center[cur], ann.rotation[cur]
    if not is_key_frame and sample_index > 0:
        prev = np.flatnonzero(ann.sample == sample_index - 1)
        t0, t1 = int(ann.sample_timestamps[sample_index - 1]), int(ann.sample_timestamps[sample_index])
        t = max(t0, min(t1, int(timestamp)))
        amount = (t - t0) / (t1 - t0)
        slot = np.full(ann.num_instances, -1, np.int64)
        slot[ann.instance[prev]] = prev
        match = slot[ann.instance[cur]]
        both = match >= 0
        if both.any():
            center = center.copy()
            rotation = rotation.copy()
            a, b = match[both], cur[both]
            # np.interp's arithmetic, so the centres equal the devkit's to the last bit
            center[both] = ann.center[a] + (t - t0) * (ann.center[b] - ann.center[a]) / (t1 - t0)
            rotation[both] = slerp(ann.rotation[a], ann.rotation[b], amount)
    return Boxes(ann.instance[cur], center, ann.wlh[cur], quaternions_to_matrices(rotation))


def to_box_frame(points: np.ndarray, center: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(N, 3) global points -> the frame of one box (x along its length, origin at its centre)."""
    return (np.asarray(points, np.float64) - center) @ rotation


def from_box_frame(points: np.ndarray, center: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    return np.asarray(points, np.float64) @ rotation.T + center


def inside_box(local: np.ndarray, wlh: np.ndarray, scale: float = 1.0, drop: float = 0.0) -> np.ndarray:
    """(N,) bool for points already in a box's frame: within the box grown by ``scale`` (w, l about the
    centre, h from the bottom) with its bottom lowered by ``drop``. Faces count as inside."""
    lo, hi = grown_extent(wlh, scale, drop)
    return np.all((local >= lo) & (local <= hi), axis=1)


def grown_extent(wlh: np.ndarray, scale: float = 1.0, drop: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """The corners (lo (3,), hi (3,)) of a box grown as SurroundOcc grows it, in the box's frame: the
    bottom-centred box lowered by ``drop`` with every size times ``scale`` (so the height grows upwards
    from the lowered bottom)."""
    w, l, h = np.asarray(wlh, np.float64)
    bottom = -h / 2 - drop
    return np.array([-scale * l / 2, -scale * w / 2, bottom]), np.array(
        [scale * l / 2, scale * w / 2, bottom + scale * h]
    )


def points_in_boxes(points: np.ndarray, boxes: Boxes, scale: float = 1.0, drop: float = 0.0) -> np.ndarray:
    """(N, 3) global points -> (N,) int64: the index (into ``boxes``) of the first box holding each point,
    -1 for none. Only the points in each box's x-extent are tested (a sort by x and two binary searches
    per box), so the cost grows with the points near boxes, not with points times boxes."""
    points = np.asarray(points, np.float64)
    owner = np.full(len(points), -1, np.int64)
    if len(boxes) == 0 or len(points) == 0:
        return owner
    order = np.argsort(points[:, 0], kind="stable")
    xs = points[order, 0]
    for k in range(len(boxes)):
        lo_k, hi_k = grown_extent(boxes.wlh[k], scale, drop)
        reach = float(np.linalg.norm(np.maximum(-lo_k, hi_k)))  # no point of the grown box is farther from the centre
        lo, hi = np.searchsorted(xs, [boxes.center[k, 0] - reach, boxes.center[k, 0] + reach])
        if hi <= lo:
            continue
        cand = order[lo:hi]
        cand = cand[owner[cand] < 0]
        if not len(cand):
            continue
        local = to_box_frame(points[cand], boxes.center[k], boxes.rotation[k])
        owner[cand[inside_box(local, boxes.wlh[k], scale, drop)]] = k
    return owner
