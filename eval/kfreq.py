"""k-frequency (paper Tab. 5-6): how often the adaptive fuser chose each k, overall and in scenes where
small or large targets dominate the labels.

Each prediction file may carry the histogram of the chosen k over its non-empty query voxels. Samples are
grouped (by ``sample``, the default, or by ``scene``: all keyframes of a nuScenes scene together) and
each group is assigned from its ground-truth labels:

- the rule that calls a group small-target or large-target lives in ``tacocc/targets.py`` (shared with
  prep, which stores the counts as cache tags): by default, more small objects than large ones (objects
  are bird's-eye-view connected components per class) means ``small``; ``tie`` for equal counts;
  ``all`` holds every group.

Memory: grouping by sample assigns each sample at once; grouping by scene keeps one small record per
scene until the end (never per-sample arrays).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

import numpy as np

from tacocc.targets import TARGET_RULES, assign

KFREQ_RULES = TARGET_RULES
KFREQ_GROUPINGS = ("sample", "scene")
BUCKETS = ("all", "small", "large", "tie")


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

    def add(
        self,
        scene: str,
        targets: Optional[Tuple[int, int]],
        k_values: Optional[np.ndarray],
        k_counts: Optional[np.ndarray],
    ) -> None:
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
