"""`tacocc-ablate`: train, predict and evaluate the paper's ablation rows (Tab. 3 and 4) by name, and print
them side by side.

    tacocc-ablate --cache CACHE --out DIR [--preset tiny] [--rows base fix_k dynamic_k] [--steps N]

Each row trains into ``DIR/<row>`` (resumable: rerunning continues unfinished rows and skips finished
ones), predicts the ``--split`` into ``DIR/<row>/pred``, and the tables are written to ``DIR/tables``
(md, json, csv and the per-class IoU chart), with the paper's rows beside them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional, Sequence

from tacocc.cli_options import add_output_options, add_preset_option, formatter, output_mode
from tacocc.errors import DataError
from tacocc.model.config import ABLATIONS, TACOccConfig
from tacocc.train.config import TrainConfig

DEFAULT_ROWS = ("base", "fix_k", "dynamic_k")
TABLE_FORMATS = ("md", "json", "csv")


def ablation_configs(base: TACOccConfig, rows: Sequence[str]) -> dict:
    """{row: the base config with that ablation}; an unknown row is a ValueError naming the known ones."""
    unknown = [r for r in rows if r not in ABLATIONS]
    if unknown:
        raise ValueError(f"unknown ablation {unknown[0]!r}: ablations are {', '.join(ABLATIONS)}")
    return {row: ABLATIONS[row](base) for row in rows}


def run_ablation(
    base: TACOccConfig,
    rows: Sequence[str],
    train_cfg: TrainConfig,
    cache: Path,
    out: Path,
    split: str = "val",
    ranges: Optional[Sequence[float]] = None,
    show_progress: bool = True,
    print_results: bool = True,
):
    """Train, predict and score every row of ``base``; returns (results, tables) as `tacocc_eval.report.score_runs`.

    ``ranges``: per-range windows in metres (None: the label set's defaults). The tables and the per-class
    chart are written under ``out/tables``."""
    from tacocc.cache.manifest import read_manifest
    from tacocc.labelsets import labelset_by_name
    from tacocc.train.checkpoint import latest_checkpoint, load_checkpoint
    from tacocc.train.loop import train
    from tacocc.train.predict import predict

    from .evaluate import EvalConfig
    from .labels import CacheLabels
    from .ranges import check_ranges
    from .report import print_tables, score_runs, write_report
    from .runs import PredictionRun

    configs = ablation_configs(base, rows)
    out = Path(out)
    runs = []
    for row, cfg in configs.items():
        run = out / row
        last = latest_checkpoint(run)
        done = last is not None and int(load_checkpoint(last)["step"]) >= train_cfg.steps
        if not done:
            if print_results:
                print(f"tacocc-ablate: training {cfg.name} ({train_cfg.steps} steps) into {run}")
            train(cfg, train_cfg, cache, run, resume=last is not None, show_progress=show_progress)
        predict(run, cache, run / "pred", split, show_progress=show_progress)
        runs.append(PredictionRun(row, run / "pred"))

    labelset = labelset_by_name(read_manifest(cache).get("labelset", "nuscenes"))
    windows = labelset.default_ranges if ranges is None else ranges
    config = EvalConfig(
        grid=labelset.grid,
        ranges=tuple(check_ranges(list(windows), "square")) if windows else (),
        labelset=labelset,
        absent_classes="zero" if labelset.name == "semantickitti" else "skip",
    )
    source = CacheLabels(cache, split, labelset.grid, "camera" if labelset.name == "occ3d" else "none")
    results, tables = score_runs(source, runs, config, compare_published=True, progress=show_progress)
    for r in results:
        for line in r.inventory.describe(r.run):
            print(f"tacocc-ablate: warning: {line}", file=sys.stderr)
    if print_results:
        print_tables(source.description, tables)
    written = write_report(
        out / "tables", TABLE_FORMATS, results, config, source.description, tables, figures=True, compare_published=True
    )
    if print_results:
        print(f"\nwrote {len(written)} files under {out / 'tables'}")
    return results, tables


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tacocc-ablate", description=__doc__, formatter_class=formatter(raw_description=True)
    )
    p.add_argument("--cache", type=Path, required=True, help="the cache to train on and evaluate")
    p.add_argument("--out", type=Path, required=True, help="folder for the rows' runs and the tables")
    add_preset_option(p, help="the preset the rows modify")
    p.add_argument("--rows", nargs="+", default=list(DEFAULT_ROWS), help=f"ablation names: {', '.join(ABLATIONS)}")
    p.add_argument("--steps", type=int, default=None, help="training steps per row (default: the preset's)")
    p.add_argument(
        "--set",
        dest="overrides",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="config overrides for every row: training's (lr=1e-3) or the model's (head.max_refine=8192)",
    )
    p.add_argument("--split", default="val", help="the split to evaluate")
    p.add_argument(
        "--ranges",
        nargs="*",
        type=float,
        default=None,
        help="per-range windows in metres (default: the label set's: 25 50 100 for nuScenes, none for SemanticKITTI)",
    )
    add_output_options(p)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    from tacocc.presets import apply_run_overrides, model_config, train_config
    from tacocc.train.loop import TrainingDiverged

    p = build_parser()
    args = p.parse_args(argv)
    progress, print_results = output_mode(args)
    try:
        if "/" in args.preset:
            raise ValueError(f"--preset {args.preset}: give a preset without an ablation; --rows names the ablations")
        overrides = list(args.overrides) + ([f"steps={args.steps}"] if args.steps else [])
        base, train_cfg = apply_run_overrides(model_config(args.preset), train_config(args.preset), overrides)
        ablation_configs(base, args.rows)
    except ValueError as exc:
        p.error(str(exc))
    try:
        run_ablation(
            base,
            args.rows,
            train_cfg,
            args.cache,
            args.out,
            args.split,
            args.ranges,
            show_progress=progress,
            print_results=print_results,
        )
    except (DataError, TrainingDiverged) as exc:
        print(f"tacocc-ablate: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
