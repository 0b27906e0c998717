"""k-frequency (paper Tab. 5-6): how often the adaptive fuser chose each k, overall and in scenes where
small or large targets dominate the labels.

Each prediction file may carry the histogram of the chosen k over its non-empty query voxels. Samples are
grouped (by ``sample``, the default, or by ``scene``: all keyframes of a nuScenes scene together) and
each group is assigned from its ground-truth labels:

- small targets: pedestrian, bicycle, motorcycle, traffic_cone, barrier; large targets: car, bus, truck,
  trailer, construction_vehicle (``tacocc.classes.SMALL_TARGETS`` / ``LARGE_TARGETS``).
- rule ``objects`` (default): count targets, as the paper's "scenarios with more small targets" does.
  A target is an 8-connected component, in bird's-eye view, of the voxel columns that hold one class
  (columns of one class that touch are one object). Counting voxels instead would call nearly every
  scene "large": one car covers about as many voxels as 30 pedestrians.
- rule ``voxels``: compare the numbers of small-target and large-target voxels.
- the group is ``small`` when its small count is larger, ``large`` when its large count is larger, and
  ``tie`` otherwise (equal counts, including none of either); ``all`` holds every group.

Memory: grouping by sample assigns each sample at once; grouping by scene keeps one small record per
scene until the end (never per-sample arrays).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

import cv2
import numpy as np

from tacocc.classes import CLASS_INDEX, LARGE_TARGETS, SMALL_TARGETS

KFREQ_RULES = ("objects", "voxels")
KFREQ_GROUPINGS = ("sample", "scene")
BUCKETS = ("all", "small", "large", "tie")

_SMALL = tuple(CLASS_INDEX[c] for c in SMALL_TARGETS)
_LARGE = tuple(CLASS_INDEX[c] for c in LARGE_TARGETS)
_TARGET_CLASSES = _SMALL + _LARGE
# class value -> slot in the per-class BEV stack (0..9), or -1 for a non-target (incl. 0 and 255).
_SLOT = np.full(256, -1, dtype=np.int64)
_SLOT[list(_TARGET_CLASSES)] = np.arange(len(_TARGET_CLASSES))


def target_counts(labels: np.ndarray, rule: str = "objects") -> Tuple[int, int]:
    """(small, large) target counts of one (X, Y, Z) uint8 label volume under ``rule``."""
    labels = np.asarray(labels)
    if labels.ndim != 3 or labels.dtype != np.uint8:
        raise ValueError(f"labels must be (X, Y, Z) uint8, got {labels.dtype} {labels.shape}")
    if rule == "voxels":
        hist = np.bincount(labels.reshape(-1), minlength=256)
        return int(hist[list(_SMALL)].sum()), int(hist[list(_LARGE)].sum())
    if rule != "objects":
        raise ValueError(f"k-frequency rule must be one of {KFREQ_RULES}, got {rule!r}")
    nx, ny, nz = labels.shape
    flat = labels.reshape(-1)
    slot = _SLOT[flat]
    voxels = np.flatnonzero(slot >= 0)
    bev = np.zeros((len(_TARGET_CLASSES), nx * ny), dtype=np.uint8)
    bev[slot[voxels], voxels // nz] = 1  # C-order: flat index = (x * ny + y) * nz + z
    counts = []
    for s in range(len(_TARGET_CLASSES)):
        plane = bev[s].reshape(nx, ny)
        n = cv2.connectedComponents(plane, connectivity=8)[0] - 1 if plane.any() else 0
        counts.append(int(n))
    return sum(counts[: len(_SMALL)]), sum(counts[len(_SMALL):])


def assign(small: int, large: int) -> str:
    """'small', 'large' or 'tie'."""
    return "small" if small > large else "large" if large > small else "tie"


@dataclass
class KHist:
    """A histogram of chosen k and the number of groups (samples or scenes) behind it."""

    counts: Dict[int, int] = field(default_factory=dict)
    groups: int = 0

    def add(self, k_values: np.ndarray, k_counts: np.ndarray) -> None:
        for k, c in zip(k_values.tolist(), k_counts.tolist()):
            self.counts[k] = self.counts.get(k, 0) + c

    def merge(self, other: "KHist") -> None:
        self.add(np.asarray(list(other.counts)), np.asarray(list(other.counts.values())))
        self.groups += other.groups

    @property
    def queries(self) -> int:
        return sum(self.counts.values())


@dataclass
class _Pending:
    small: int = 0
    large: int = 0
    hist: KHist = field(default_factory=KHist)
    has_k: bool = False


class KFrequency:
    """Streaming k-frequency of one run. ``add`` once per evaluated sample (with or without k)."""

    def __init__(self, group_by: str = "sample"):
        if group_by not in KFREQ_GROUPINGS:
            raise ValueError(f"k-frequency grouping must be one of {KFREQ_GROUPINGS}, got {group_by!r}")
        self.group_by = group_by
        self.buckets: Dict[str, KHist] = {b: KHist() for b in BUCKETS}
        self.samples_with_k = 0
        self._pending: Dict[str, _Pending] = {}

    def add(self, scene: str, targets: Optional[Tuple[int, int]], k_values: Optional[np.ndarray],
            k_counts: Optional[np.ndarray]) -> None:
        """One sample: its scene name, its (small, large) target counts (None when it has no k, since
        then they are only needed to assign its scene) and its k histogram (or None)."""
        has_k = k_values is not None
        self.samples_with_k += int(has_k)
        if self.group_by == "sample":
            if has_k:
                hist = KHist(groups=1)
                hist.add(k_values, k_counts)
                self._file(assign(*targets), hist)
            return
        pending = self._pending.setdefault(scene, _Pending())
        if targets is not None:
            pending.small += targets[0]
            pending.large += targets[1]
        if has_k:
            pending.hist.add(k_values, k_counts)
            pending.has_k = True

    def _file(self, bucket: str, hist: KHist) -> None:
        self.buckets["all"].merge(hist)
        self.buckets[bucket].merge(hist)

    def finish(self) -> Dict[str, KHist]:
        """The buckets ('all', 'small', 'large', 'tie'); assigns pending scenes."""
        for pending in self._pending.values():
            if pending.has_k:
                pending.hist.groups = 1
                self._file(assign(pending.small, pending.large), pending.hist)
        self._pending.clear()
        return self.buckets

    @property
    def needs_targets_without_k(self) -> bool:
        """Grouping by scene assigns a scene from all its labels, also those of samples without k."""
        return self.group_by == "scene"
