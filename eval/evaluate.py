"""The streaming evaluation: one pass over the split's samples, every run scored side by side.

Per sample the labels are read once; each run's prediction is read, validated and folded into that run's
accumulators (range-ring confusion matrices, k-frequency, efficiency), then dropped. A reader thread
loads the next sample meanwhile. Memory does not grow with the number of samples.

Missing predictions (``missing``): ``error`` (default) stops before any work and names them; ``empty``
scores each as an all-free prediction, as a benchmark server would; ``skip`` leaves the samples out of
that run's metrics. Every case is reported in the result.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from tacocc.errors import DataError
from tacocc.grid import GridSpec
from tacocc.labelsets import NUSCENES, LabelSet
from tacocc.predictions import Prediction, prediction_path, read_prediction
from tacocc.targets import target_counts

from .efficiency import Efficiency, EfficiencySummary
from .kfreq import KFREQ_RULES, KFrequency, KHist
from .labels import LabelSource
from .metrics import ABSENT_CLASSES, ConfusionAccumulator, ConfusionCoder, Scores, scores
from .ranges import cumulative, range_rings
from .runs import MISSING_POLICIES, Inventory, PredictionRun, check_names, inventory

# (token, ground truth, {run name: predicted labels, or None when it has none}) for each sample.
SampleObserver = Callable[[str, np.ndarray, Dict[str, Optional[np.ndarray]]], None]
# (prediction file, label grid, number of classes) -> the validated prediction
PredictionReader = Callable[[Path, GridSpec, int], Prediction]


@dataclass(frozen=True)
class EvalConfig:
    grid: GridSpec
    ranges: Tuple[float, ...] = (25.0, 50.0, 100.0)
    range_mode: str = "square"
    missing: str = "error"
    kfreq_rule: str = "objects"
    kfreq_by: str = "sample"
    labelset: LabelSet = NUSCENES
    absent_classes: str = "skip"  # what the mean does with a class in neither labels nor predictions (metrics.py)
    read_prediction: PredictionReader = read_prediction  # Occ3D: also the challenge's own file format

    @property
    def num_classes(self) -> int:
        return self.labelset.num_classes


@dataclass
class RunResult:
    """Everything measured for one run."""

    run: PredictionRun
    range_names: Tuple[str, ...]  # one per requested range, then "all"
    confusion: np.ndarray  # (len(range_names), C, C) int64, cm[gt, pred] within each range
    samples_scored: int  # samples with a prediction (plus missing ones under ``missing='empty'``)
    inventory: Inventory
    missing_policy: str
    kfreq: Dict[str, KHist] = field(default_factory=dict)
    samples_with_k: int = 0
    efficiency: Optional[EfficiencySummary] = None
    absent_classes: str = "skip"

    @property
    def name(self) -> str:
        return self.run.name

    def scores(self, range_name: str = "all") -> Scores:
        return scores(self.confusion[self.range_names.index(range_name)], self.absent_classes)


def evaluate(
    source: LabelSource,
    runs: Sequence[PredictionRun],
    config: EvalConfig,
    observer: Optional[SampleObserver] = None,
    progress: bool = False,
) -> List[RunResult]:
    """Score every run against ``source`` (see the module docstring)."""
    if not runs:
        raise ValueError("evaluate needs at least one run")
    if config.missing not in MISSING_POLICIES:
        raise ValueError(f"missing must be one of {MISSING_POLICIES}, got {config.missing!r}")
    if config.absent_classes not in ABSENT_CLASSES:
        raise ValueError(f"absent_classes must be one of {ABSENT_CLASSES}, got {config.absent_classes!r}")
    if config.kfreq_rule not in KFREQ_RULES:
        raise ValueError(f"kfreq_rule must be one of {KFREQ_RULES}, got {config.kfreq_rule!r}")
    check_names(runs)
    tokens = list(source.tokens())
    inventories = [inventory(run, tokens) for run in runs]
    if config.missing == "error":
        for run, inv in zip(runs, inventories):
            if inv.missing:
                raise DataError(
                    run.directory,
                    f"{len(inv.missing)} of {len(tokens)} samples have no prediction, e.g. "
                    f"{', '.join(inv.missing[:5])} (--missing empty scores them as all-free, "
                    f"--missing skip leaves them out)",
                )

    rings = range_rings(config.grid, config.ranges, config.range_mode) if config.ranges else None
    coder = ConfusionCoder(
        config.num_classes, None if rings is None else rings.rings, 1 if rings is None else rings.num_rings
    )
    acc = [ConfusionAccumulator(config.num_classes, coder.num_regions) for _ in runs]
    kfreq = [KFrequency(config.kfreq_by) for _ in runs]
    eff = [Efficiency() for _ in runs]

    def load(token: str) -> Tuple[np.ndarray, List[Optional[Prediction]]]:
        gt = source.labels(token)
        if gt.shape != tuple(config.grid.shape) or gt.dtype != np.uint8:
            raise DataError(None, f"labels are {gt.dtype} {gt.shape}, expected uint8 {tuple(config.grid.shape)}", token)
        preds = [
            config.read_prediction(prediction_path(run.directory, token), config.grid, config.num_classes)
            if token in inv.present
            else None
            for run, inv in zip(runs, inventories)
        ]
        return gt, preds

    # One thread reads and validates sample i + 1 (file reads and zlib release the GIL) while this one
    # counts sample i: at most two samples in memory.
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(load, tokens[0]) if tokens else None
        for n, token in enumerate(tqdm(tokens, desc="tacocc-eval", unit="sample", disable=not progress)):
            gt, preds = pending.result()
            pending = pool.submit(load, tokens[n + 1]) if n + 1 < len(tokens) else None
            base = coder.base(gt)
            scene = source.scene(token)
            targets: List[Tuple[int, int]] = []  # computed at most once per sample, shared by the runs
            seen: Dict[str, Optional[np.ndarray]] = {}
            for i, (run, pred) in enumerate(zip(runs, preds)):
                if pred is not None:
                    acc[i].add(coder.count(base, pred.labels))
                    eff[i].add(pred.latency_ms, pred.peak_memory_mb)
                elif config.missing == "empty":
                    acc[i].add(coder.count(base, None))
                else:
                    seen[run.name] = None
                    continue
                has_k = pred is not None and pred.k_values is not None
                if (has_k or kfreq[i].needs_targets_without_k) and not targets:
                    targets.append(target_counts(gt, config.kfreq_rule, config.labelset))
                kfreq[i].add(
                    scene,
                    targets[0] if targets else None,
                    pred.k_values if has_k else None,
                    pred.k_counts if has_k else None,
                )
                seen[run.name] = None if pred is None else pred.labels
            if observer is not None:
                observer(token, gt, seen)

    names = rings.labels if rings is not None else ("all",)
    results = []
    for i, (run, inv) in enumerate(zip(runs, inventories)):
        results.append(
            RunResult(
                run=run,
                range_names=names,
                confusion=cumulative(acc[i].matrix),
                samples_scored=acc[i].num_samples,
                inventory=inv,
                missing_policy=config.missing,
                kfreq=kfreq[i].finish(),
                samples_with_k=kfreq[i].samples_with_k,
                efficiency=eff[i].summary(),
                absent_classes=config.absent_classes,
            )
        )
    return results
