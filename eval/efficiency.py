"""Efficiency (paper Tab. 4 and 7): per-sample latency and peak memory recorded in the prediction files.

Latency is summarised by its mean, median and maximum over the samples that recorded one (the median is
robust to a slow first, warm-up sample); memory by its maximum (the peak of the run). Keeping one float
per sample (48 KB for the 6,019 nuScenes val samples) is what makes the median exact.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np


@dataclass(frozen=True)
class EfficiencySummary:
    samples_with_latency: int
    latency_mean_ms: float  # NaN when no sample recorded a latency
    latency_median_ms: float
    latency_max_ms: float
    samples_with_memory: int
    peak_memory_mb: float  # NaN when no sample recorded memory

    @property
    def present(self) -> bool:
        return self.samples_with_latency > 0 or self.samples_with_memory > 0


@dataclass
class Efficiency:
    """Streaming collector of one run's latency and memory."""

    latencies_ms: List[float] = field(default_factory=list)
    peak_memory_mb: Optional[float] = None
    samples_with_memory: int = 0

    def add(self, latency_ms: Optional[float], peak_memory_mb: Optional[float]) -> None:
        if latency_ms is not None:
            self.latencies_ms.append(float(latency_ms))
        if peak_memory_mb is not None:
            self.samples_with_memory += 1
            self.peak_memory_mb = max(self.peak_memory_mb or 0.0, float(peak_memory_mb))

    def summary(self) -> EfficiencySummary:
        lat = np.asarray(self.latencies_ms, dtype=np.float64)
        nan = float("nan")
        return EfficiencySummary(
            samples_with_latency=int(lat.size),
            latency_mean_ms=float(lat.mean()) if lat.size else nan,
            latency_median_ms=float(np.median(lat)) if lat.size else nan,
            latency_max_ms=float(lat.max()) if lat.size else nan,
            samples_with_memory=self.samples_with_memory,
            peak_memory_mb=nan if self.peak_memory_mb is None else self.peak_memory_mb,
        )
