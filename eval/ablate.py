"""`tacocc-ablate`: train, predict and evaluate the paper's ablation rows (Tab. 3 and 4) by name, and print
them side by side.

    tacocc-ablate --cache CACHE --out DIR [--config tiny] [--rows base fix_k dynamic_k] [--steps N]

Each row trains into ``DIR/<row>`` (resumable: rerunning continues unfinished rows and skips finished
ones), predicts the ``--split`` into ``DIR/<row>/pred``, and the tables are written to ``DIR/tables``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional

from tacocc.errors import DataError

DEFAULT_ROWS = ("base", "fix_k", "dynamic_k")


def main(argv: Optional[List[str]] = None) -> int:
    from tacocc.model.config import ABLATIONS, config_by_name
    from tacocc.train.checkpoint import latest_checkpoint, load_checkpoint
    from tacocc.train.config import TRAIN_PRESETS, apply_overrides
    from tacocc.train.loop import TrainingDiverged, train
    from tacocc.train.predict import predict

    from .cli import main as eval_main

    p = argparse.ArgumentParser(prog="tacocc-ablate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--config", default="tiny", help="the preset the rows modify")
    p.add_argument("--rows", nargs="+", default=list(DEFAULT_ROWS), help=f"ablation names: {', '.join(ABLATIONS)}")
    p.add_argument("--steps", type=int, default=None, help="training steps per row")
    p.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE", help="TrainConfig overrides for every row")
    p.add_argument("--split", default="val", help="the split to evaluate")
    p.add_argument("--ranges", nargs="*", type=float, default=None,
                   help="per-range windows (default: the label set's: 25 50 100 m for nuScenes, none for SemanticKITTI)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    try:
        configs = {row: config_by_name(f"{args.config}/{row}") for row in args.rows}
        train_cfg = TRAIN_PRESETS.get(args.config, TRAIN_PRESETS["tiny"])()
        train_cfg = apply_overrides(train_cfg, list(args.overrides) + ([f"steps={args.steps}"] if args.steps else []))
    except ValueError as exc:
        p.error(str(exc))
    preds = []
    try:
        for row, cfg in configs.items():
            run = args.out / row
            last = latest_checkpoint(run)
            done = last is not None and int(load_checkpoint(last)["step"]) >= train_cfg.steps
            if not done:
                print(f"tacocc-ablate: training {cfg.name} ({train_cfg.steps} steps) into {run}")
                train(cfg, train_cfg, args.cache, run, resume=last is not None, show_progress=not args.quiet)
            predict(run, args.cache, run / "pred", args.split, show_progress=not args.quiet)
            preds += ["--pred", f"{row}={run / 'pred'}"]
    except (DataError, TrainingDiverged) as exc:
        print(f"tacocc-ablate: error: {exc}", file=sys.stderr)
        return 1
    ranges = [] if args.ranges is None else ["--ranges", *[f"{r:g}" for r in args.ranges]]
    return eval_main([*preds, "--cache", str(args.cache), "--split", args.split, *ranges, "--compare-published",
                      "--out", str(args.out / "tables"), "--format", "md", "json", "csv", "--figures"])


if __name__ == "__main__":
    sys.exit(main())
