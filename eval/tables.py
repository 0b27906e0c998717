"""The paper's tables from evaluation results, optionally beside the published rows.

A ``Table`` holds raw values (IoUs in percent, latency in seconds, memory in GB = MiB / 1024 as the
paper prints them); ``render.py`` formats them. Published rows carry ``source = "paper"``.

- ``summary``: one row per run, side by side, with the change from the first run (ablations, Tab. 3-4).
- ``per_class``: IoU, mIoU and the 16 classes in the paper's column order (Tab. 1).
- ``ranges``: IoU and mIoU within each BEV window (appendix table; the paper's rows only for the
  square windows, the reading docs/design.md gives them).
- ``kfreq``: queries per chosen k, overall and in small-/large-target groups (Tab. 5-6).
- ``efficiency``: latency and peak memory when the prediction files carry them (Tab. 7).
- ``paper_components`` / ``paper_k_range``: the paper's ablation tables, for reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence

from tacocc.labelsets import NUSCENES, LabelSet

from .evaluate import RunResult
from .kfreq import BUCKETS
from .published import published_tables

Cell = Any  # str, int, float (NaN = no value) or None

PAPER = "paper"
OURS = "ours"


@dataclass
class Table:
    key: str  # file stem and JSON key
    title: str
    columns: List[str]
    rows: List[List[Cell]] = field(default_factory=list)
    formats: Dict[str, str] = field(default_factory=dict)  # column -> format spec for floats, default ".1f"
    notes: List[str] = field(default_factory=list)
    transpose_in_terminal: bool = False

    def column(self, name: str) -> List[Cell]:
        i = self.columns.index(name)
        return [row[i] for row in self.rows]


def _pct(x: float) -> float:
    return 100.0 * x if not math.isnan(x) else float("nan")


def summary_table(results: Sequence[RunResult]) -> Table:
    deltas = len(results) > 1
    t = Table(
        "summary",
        "Runs side by side (IoU / mIoU in %" + (", change from the first run)" if deltas else ")"),
        ["run", "samples", "missing", "IoU", "mIoU"] + (["dIoU", "dmIoU"] if deltas else []),
        formats={"dIoU": "+.1f", "dmIoU": "+.1f"},
    )
    first = results[0].scores()
    for r in results:
        s = r.scores()
        row = [r.name, r.samples_scored, len(r.inventory.missing), _pct(s.geometry_iou), _pct(s.miou)]
        if deltas:
            row += [_pct(s.geometry_iou - first.geometry_iou), _pct(s.miou - first.miou)]
        t.rows.append(row)
    policy = results[0].missing_policy
    if any(r.inventory.missing for r in results):
        t.notes.append(
            f"missing predictions were {'scored as all-free' if policy == 'empty' else 'left out'} (--missing {policy})"
        )
    return t


# How each benchmark's official evaluator averages, said under every per-class table.
MIOU_CONVENTIONS = {
    "nuscenes": "mIoU: mean over classes 1..16, as SurroundOcc's evaluation; a class in neither labels nor "
    "predictions has no IoU and is left out of the mean (SurroundOcc's script would print NaN; on the "
    "real val split every class is present)",
    "occ3d": "mIoU: mean over the challenge's classes 0..16 (others and the 16 nuScenes classes; free is 17 and "
    "only enters the IoU) on the masked voxels, one confusion matrix over the split, classes with no IoU "
    "skipped, as the Occ3D challenge's Metric_mIoU (np.nanmean)",
    "semantickitti": "mIoU: mean over classes 1..19 with a class in neither labels nor predictions counted as 0, as "
    "semantic-kitti-api's evaluate_completion.py (the SSC benchmark's score)",
}


def per_class_table(
    results: Sequence[RunResult], compare_published: bool = False, labelset: LabelSet = NUSCENES
) -> Table:
    """IoU, mIoU and every semantic class in the paper's column order (Tab. 1 nuScenes, Tab. 2 KITTI;
    Occ3D: the challenge's order, others first)."""
    names, order = labelset.table_order, [i - 1 for i in labelset.table_indices]  # class_iou starts at class 1
    iou = "IoU (completion)" if labelset.name == "semantickitti" else "IoU"
    t = Table(
        "per_class",
        f"Semantic occupancy on the {labelset.name} label grid (IoU per class, %)",
        ["method", "source", iou, "mIoU", *names],
        transpose_in_terminal=True,
    )
    for r in results:
        s = r.scores()
        t.rows.append([r.name, OURS, _pct(s.geometry_iou), _pct(s.miou), *[_pct(s.class_iou[i]) for i in order]])
        if s.num_defined < len(names):
            cm = r.confusion[r.range_names.index("all")]
            absent = [labelset.class_names[i] for i in labelset.table_indices if cm[i].sum() + cm[:, i].sum() == 0]
            shown = ", ".join(absent[:6]) + (", ..." if len(absent) > 6 else "")
            if r.absent_classes == "zero":
                t.notes.append(
                    f"{r.name}: {len(absent)} classes appear in neither labels nor predictions ({shown}); "
                    f"they count as IoU 0 in its mean over all {len(names)} (--absent-classes skip leaves them out)"
                )
            else:
                t.notes.append(
                    f"{r.name}: {len(absent)} classes appear in neither labels nor predictions ({shown}); "
                    f"no IoU, so its mIoU is the mean over the other {s.num_defined}"
                )
    if labelset.name in MIOU_CONVENTIONS:
        convention = MIOU_CONVENTIONS[labelset.name]
        if results and results[0].absent_classes == "skip" and labelset.name == "semantickitti":
            convention = (
                "mIoU: mean over the classes 1..19 that occur in the labels or the predictions (--absent-classes "
                "skip; the SSC benchmark counts an absent class as 0)"
            )
        t.notes.append(convention)
    if compare_published:
        pub = published_tables()[labelset.published_key]
        for row in pub["rows"]:
            t.rows.append(
                [
                    row["method"],
                    pub.get("source_label", PAPER),
                    row.get("IoU", float("nan")),
                    row["mIoU"],
                    *[row.get("per_class", {}).get(c, float("nan")) for c in names],
                ]
            )
        t.notes.append(
            pub.get("note")
            or (
                "paper rows: nuScenes val with SurroundOcc labels, as published"
                if labelset.name == "nuscenes"
                else "paper rows: SemanticKITTI test set (Tab. 2), as published"
            )
        )
    return t


def ranges_table(results: Sequence[RunResult], range_mode: str, compare_published: bool = False) -> Optional[Table]:
    names = [n for n in results[0].range_names if n != "all"]
    if not names:
        return None
    t = Table(
        "ranges",
        f"IoU / mIoU (%) within {range_mode} BEV windows around the lidar",
        ["method", "source", *[f"IoU_{n}" for n in names], *[f"mIoU_{n}" for n in names]],
    )
    for r in results:
        sc = [r.scores(n) for n in names]
        t.rows.append([r.name, OURS, *[_pct(s.geometry_iou) for s in sc], *[_pct(s.miou) for s in sc]])
    t.notes.append("square: |x|, |y| <= range/2; radial: sqrt(x^2 + y^2) <= range/2 (voxel centres, lidar frame)")
    if compare_published and range_mode == "square":
        pub = published_tables()["ranges"]
        for row in pub["rows"]:
            values = dict(zip(pub["columns"], row))
            t.rows.append(
                [
                    values["method"],
                    PAPER,
                    *[values.get(f"IoU_{n}", float("nan")) for n in names],
                    *[values.get(f"mIoU_{n}", float("nan")) for n in names],
                ]
            )
        t.notes.append("the paper does not define its windows; its rows are shown for the square reading")
    return t


def kfreq_table(
    results: Sequence[RunResult],
    rule: str,
    group_by: str,
    compare_published: bool = False,
    labelset: LabelSet = NUSCENES,
) -> Optional[Table]:
    with_k = [r for r in results if r.samples_with_k]
    if not with_k and not compare_published:
        return None
    pub = published_tables()["k_frequency"] if compare_published else None
    ks = sorted({k for r in with_k for h in r.kfreq.values() for k in h.counts})
    if pub is not None:
        ks = sorted(set(ks) | {int(k) for b in pub.values() for k in b["freq"]})
    t = Table(
        "kfreq",
        "Chosen k over non-empty queries (count and % of the group's queries)",
        ["method", "source", "targets", group_by + "s", "queries", *[c for k in ks for c in (f"k={k}", f"k={k} %")]],
        formats={f"k={k}": "d" for k in ks},
    )
    for r in with_k:
        for bucket in BUCKETS:
            h = r.kfreq[bucket]
            q = h.queries
            cells = [v for k in ks for v in (h.counts.get(k, 0), 100.0 * h.counts.get(k, 0) / q if q else float("nan"))]
            t.rows.append([r.name, OURS, bucket, h.groups, q, *cells])
    counted = "BEV connected components per class" if rule == "objects" else "voxels"
    t.notes.append(
        f"a {group_by} is 'small' when its labels hold more small targets ({', '.join(labelset.small_targets)}) "
        f"than large ones ({', '.join(labelset.large_targets)}), 'large' when "
        f"fewer, 'tie' when as many; counted as {counted} (--kfreq-rule {rule})"
    )
    if pub is not None:
        for bucket, key in (("small", "small_target_scenes"), ("large", "large_target_scenes")):
            q = pub[key]["queries"]
            freq = {int(k): v for k, v in pub[key]["freq"].items()}
            t.rows.append(
                [
                    "TACOcc",
                    PAPER,
                    bucket,
                    None,
                    q,
                    *[v for k in ks for v in (freq.get(k, 0), 100.0 * freq.get(k, 0) / q)],
                ]
            )
    return t


def efficiency_table(results: Sequence[RunResult], compare_published: bool = False) -> Optional[Table]:
    timed = [r for r in results if r.efficiency is not None and r.efficiency.present]
    if not timed and not compare_published:
        return None
    t = Table(
        "efficiency",
        "Inference latency (s) and peak memory (GB) recorded in the prediction files",
        [
            "method",
            "source",
            "samples_timed",
            "latency_mean_s",
            "latency_median_s",
            "latency_max_s",
            "peak_memory_GB",
            "IoU",
            "mIoU",
        ],
        formats={"latency_mean_s": ".3f", "latency_median_s": ".3f", "latency_max_s": ".3f", "peak_memory_GB": ".2f"},
    )
    for r in timed:
        e, s = r.efficiency, r.scores()
        t.rows.append(
            [
                r.name,
                OURS,
                e.samples_with_latency,
                e.latency_mean_ms / 1e3,
                e.latency_median_ms / 1e3,
                e.latency_max_ms / 1e3,
                e.peak_memory_mb / 1024.0,
                _pct(s.geometry_iou),
                _pct(s.miou),
            ]
        )
    if compare_published:
        pub = published_tables()["efficiency"]
        for row in pub["rows"]:
            v = dict(zip(pub["columns"], row))
            t.rows.append(
                [
                    f"TACOcc {v['image_size']} {v['backbone']}",
                    PAPER,
                    None,
                    v["latency_s"],
                    float("nan"),
                    float("nan"),
                    v["memory_GB"],
                    v["IoU"],
                    v["mIoU"],
                ]
            )
        t.notes.append(f"paper rows: one latency per setting, on one {pub['gpu']}")
    t.notes.append("peak memory is the largest per-sample peak; GB = MiB / 1024")
    return t


def paper_ablation_tables() -> List[Table]:
    """Tab. 3 (components) and Tab. 4 (range of k), as published."""
    pub = published_tables()
    comp, krange = pub["ablation_components"], pub["k_range"]
    t3 = Table(
        "paper_components",
        "Paper Tab. 3: ablation of the components (as published)",
        list(comp["columns"]),
        [list(r) for r in comp["rows"]],
        formats={c: "d" for c in comp["columns"][:5]},
    )
    t4 = Table(
        "paper_k_range",
        f"Paper Tab. 4: range of k (as published, {krange['gpu']})",
        list(krange["columns"]),
        [list(r) for r in krange["rows"]],
        formats={"latency_s": ".2f"},
    )
    return [t3, t4]


def build_tables(
    results: Sequence[RunResult],
    range_mode: str,
    kfreq_rule: str,
    kfreq_by: str,
    compare_published: bool = False,
    labelset: LabelSet = NUSCENES,
) -> List[Table]:
    """Every table that has something to show, in a fixed order. The paper publishes its range, k and
    efficiency tables for nuScenes only, so a SemanticKITTI run compares its per-class table alone."""
    nus = compare_published and labelset.name == "nuscenes"
    tables = [
        summary_table(results),
        per_class_table(results, compare_published, labelset),
        ranges_table(results, range_mode, nus),
        kfreq_table(results, kfreq_rule, kfreq_by, nus, labelset),
        efficiency_table(results, nus),
    ]
    if nus:
        tables += paper_ablation_tables()
    return [t for t in tables if t is not None]
