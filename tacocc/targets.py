"""Which targets a keyframe's labels hold: the rule behind the k-frequency split (paper Tab. 5-6).

Small targets: pedestrian, bicycle, motorcycle, traffic_cone, barrier; large targets: car, bus, truck,
trailer, construction_vehicle (``tacocc.classes.SMALL_TARGETS`` / ``LARGE_TARGETS``).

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

from typing import Tuple

import cv2
import numpy as np

from .classes import CLASS_INDEX, LARGE_TARGETS, SMALL_TARGETS

TARGET_RULES = ("objects", "voxels")
KFREQ_GROUPINGS = ("sample", "scene")
BUCKETS = ("all", "small", "large", "tie")

_SMALL = tuple(CLASS_INDEX[c] for c in SMALL_TARGETS)
_LARGE = tuple(CLASS_INDEX[c] for c in LARGE_TARGETS)
_TARGET_CLASSES = _SMALL + _LARGE
# class value -> slot in the per-class BEV stack (0..9), or -1 for a non-target (incl. 0 and 255).
_SLOT = np.full(256, -1, dtype=np.int64)
_SLOT[list(_TARGET_CLASSES)] = np.arange(len(_TARGET_CLASSES))
_LOWEST, _HIGHEST = min(_TARGET_CLASSES), max(_TARGET_CLASSES)


def target_counts(labels: np.ndarray, rule: str = "objects") -> Tuple[int, int]:
    """(small, large) target counts of one (X, Y, Z) uint8 label volume under ``rule``."""
    labels = np.asarray(labels)
    if labels.ndim != 3 or labels.dtype != np.uint8:
        raise ValueError(f"labels must be (X, Y, Z) uint8, got {labels.dtype} {labels.shape}")
    if rule not in TARGET_RULES:
        raise ValueError(f"target rule must be one of {TARGET_RULES}, got {rule!r}")
    nx, ny, nz = labels.shape
    flat = labels.reshape(-1)
    # Targets are the rare classes 1..10: find them with uint8 compares, then work on the few voxels.
    voxels = np.flatnonzero((flat >= _LOWEST) & (flat <= _HIGHEST))
    slot = _SLOT[flat[voxels]]
    if rule == "voxels":
        per_slot = np.bincount(slot[slot >= 0], minlength=len(_TARGET_CLASSES))
        return int(per_slot[: len(_SMALL)].sum()), int(per_slot[len(_SMALL):].sum())
    keep = slot >= 0
    bev = np.zeros((len(_TARGET_CLASSES), nx * ny), dtype=np.uint8)
    bev[slot[keep], voxels[keep] // nz] = 1  # C-order: flat index = (x * ny + y) * nz + z
    counts = []
    for s in range(len(_TARGET_CLASSES)):
        plane = bev[s].reshape(nx, ny)
        counts.append(int(cv2.connectedComponents(plane, connectivity=8)[0]) - 1 if plane.any() else 0)
    return sum(counts[: len(_SMALL)]), sum(counts[len(_SMALL):])


def assign(small: int, large: int) -> str:
    """'small', 'large' or 'tie'."""
    return "small" if small > large else "large" if large > small else "tie"


