"""Score prediction runs against a label source and write the report: the functions behind `tacocc-eval`,
called directly by `tacocc-ablate`.

`score_runs` evaluates every run over the source's split and builds the tables; `print_tables` prints them
as the terminal shows them; `write_report` writes the table files (md, json, csv, tex) and, on request,
the per-class IoU chart under ``out``.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence, Tuple

from tacocc.labelsets import LabelSet

from .evaluate import EvalConfig, RunResult, SampleObserver, evaluate
from .labels import LabelSource
from .published import paper_method, published_tables
from .render import render_terminal, results_document, write_outputs
from .runs import PredictionRun
from .tables import Table, build_tables


def score_runs(
    source: LabelSource,
    runs: Sequence[PredictionRun],
    config: EvalConfig,
    compare_published: bool = False,
    observer: Optional[SampleObserver] = None,
    progress: bool = False,
) -> Tuple[List[RunResult], List[Table]]:
    """(one result per run, the tables) for ``runs`` on ``source``'s split (``config.labelset``'s classes)."""
    results = evaluate(source, runs, config, observer=observer, progress=progress)
    tables = build_tables(
        results, config.range_mode, config.kfreq_rule, config.kfreq_by, compare_published, config.labelset
    )
    return results, tables


def print_tables(description: str, tables: Sequence[Table]) -> None:
    print(f"labels: {description}")
    print("\n\n".join(render_terminal(t) for t in tables))


def write_report(
    out: Path,
    formats: Sequence[str],
    results: Sequence[RunResult],
    config: EvalConfig,
    description: str,
    tables: Sequence[Table],
    figures: bool = False,
    compare_published: bool = False,
) -> List[Path]:
    """The table files in ``formats`` under ``out`` (and ``out/figures/per_class_iou.png`` with ``figures``);
    returns the paths written."""
    document = results_document(results, config, description, tables)
    written = write_outputs(out, formats, tables, document)
    if figures:
        from .figures import save_class_iou_bars

        labelset: LabelSet = config.labelset
        paper, paper_name = None, "paper"
        rows = published_tables()[labelset.published_key]["rows"]
        if compare_published and any(r["method"].startswith("TACOcc") for r in rows):
            paper_name = paper_method(labelset.published_key)
            paper = next(r["per_class"] for r in rows if r["method"] == paper_name)
            paper_name += " (paper)"
        written.append(
            save_class_iou_bars(Path(out) / "figures" / "per_class_iou.png", results, paper, paper_name, labelset)
        )
    return written
