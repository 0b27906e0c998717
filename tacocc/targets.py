"""Which targets a keyframe's labels hold: the rule behind the k-frequency split (paper Tab. 5-6).

nuScenes small targets: pedestrian, bicycle, motorcycle, traffic_cone, barrier; large targets: car, bus,
truck, trailer, construction_vehicle. SemanticKITTI: person, bicyclist, motorcyclist, bicycle, motorcycle
against car, truck, other-vehicle (``LabelSet.small_targets`` / ``large_targets``).

- rule ``objects`` (default): count targets, as the paper's "scenarios with more small targets" does.
  A target is an 8-connected component, in bird's-eye view, of the voxel columns that hold one class
  (columns of one class that touch are one object). Counting voxels instead would call nearly every
  scene "large": one car covers about as many voxels as 30 pedestrians.
- rule ``voxels``: compare the numbers of small-target and large-target voxels.
- a keyframe (or scene) is ``small`` when its small count is larger, ``large`` when its large count is
  larger, and ``tie`` otherwise (equal counts, including none of either).

Prep stores the ``objects`` counts in the cache as tags; the evaluation computes them from the labels
with this same code, so the two always agree.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Tuple

import cv2
import numpy as np

from .labelsets import NUSCENES, LabelSet

TARGET_RULES = ("objects", "voxels")
KFREQ_GROUPINGS = ("sample", "scene")
BUCKETS = ("all", "small", "large", "tie")


@lru_cache(maxsize=None)
def _slots(labelset: LabelSet) -> Tuple[int, int, np.ndarray, int, int]:
    small = tuple(labelset.index(c) for c in labelset.small_targets)
    large = tuple(labelset.index(c) for c in labelset.large_targets)
    targets = small + large
    # class value -> slot in the per-class BEV stack, or -1 for a non-target (incl. 0 and 255).
    slot = np.full(256, -1, dtype=np.int64)
    slot[list(targets)] = np.arange(len(targets))
    return len(small), len(targets), slot, min(targets), max(targets)


def target_counts(labels: np.ndarray, rule: str = "objects", labelset: LabelSet = NUSCENES) -> Tuple[int, int]:
    """(small, large) target counts of one (X, Y, Z) uint8 label volume under ``rule``."""
    labels = np.asarray(labels)
    if labels.ndim != 3 or labels.dtype != np.uint8:
        raise ValueError(f"labels must be (X, Y, Z) uint8, got {labels.dtype} {labels.shape}")
    if rule not in TARGET_RULES:
        raise ValueError(f"target rule must be one of {TARGET_RULES}, got {rule!r}")
    n_small, n_targets, slots, lowest, highest = _slots(labelset)
    nx, ny, nz = labels.shape
    flat = labels.reshape(-1)
    # Targets are rare: find the voxels in their class range with uint8 compares, then work on few voxels.
    voxels = np.flatnonzero((flat >= lowest) & (flat <= highest))
    slot = slots[flat[voxels]]
    if rule == "voxels":
        per_slot = np.bincount(slot[slot >= 0], minlength=n_targets)
        return int(per_slot[:n_small].sum()), int(per_slot[n_small:].sum())
    keep = slot >= 0
    bev = np.zeros((n_targets, nx * ny), dtype=np.uint8)
    bev[slot[keep], voxels[keep] // nz] = 1  # C-order: flat index = (x * ny + y) * nz + z
    counts = []
    for s in range(n_targets):
        plane = bev[s].reshape(nx, ny)
        counts.append(int(cv2.connectedComponents(plane, connectivity=8)[0]) - 1 if plane.any() else 0)
    return sum(counts[:n_small]), sum(counts[n_small:])


def assign(small: int, large: int) -> str:
    """'small', 'large' or 'tie'."""
    return "small" if small > large else "large" if large > small else "tie"
