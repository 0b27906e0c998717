"""tacocc-eval: score prediction folders against SurroundOcc labels and print the paper's tables.

Metrics follow SurroundOcc: ground truth 255 is left out, counts are summed over the whole split,
geometry IoU is occupied vs free, mIoU is the mean IoU of classes 1..16 (docs/evaluation.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional

from tacocc.errors import DataError
from tacocc.grid import nuscenes_occ_grid

from .evaluate import EvalConfig, evaluate
from .kfreq import KFREQ_GROUPINGS, KFREQ_RULES
from .labels import CacheLabels, NuScenesOccLabels
from .published import paper_method, published_tables
from .ranges import RANGE_MODES, check_ranges
from .render import FORMATS, render_terminal, results_document, write_outputs
from .runs import MISSING_POLICIES, check_names, parse_run
from .tables import build_tables

GRIDS = ("nuscenes", "semantickitti")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tacocc-eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pred", action="append", required=True, metavar="[NAME=]DIR",
                   help="a folder of <token>.npz prediction files (docs/prediction_format.md); repeat to put runs "
                        "side by side (the first is the baseline of the deltas); NAME defaults to the folder name")
    src = p.add_argument_group("labels (one source)")
    src.add_argument("--occ-root", type=Path, help="SurroundOcc labels: <occ-root>/samples/<lidar file>.npy")
    src.add_argument("--dataroot", type=Path, help="nuScenes dataroot holding <version>/{scene,sample,sample_data}.json")
    src.add_argument("--version", help="nuScenes version folder, e.g. v1.0-trainval")
    src.add_argument("--split", default="val",
                     help="a split of <dataroot>/<version>/splits.json, or 'all' for every scene (default: val)")
    src.add_argument("--cache", type=Path, help="a tacocc Parquet cache (tacocc-prep nuscenes --out); labels and scenes from it")
    p.add_argument("--grid", choices=GRIDS, default="nuscenes", help="label grid (default: nuscenes, 200x200x16)")
    p.add_argument("--ranges", type=float, nargs="*", default=[25.0, 50.0, 100.0], metavar="M",
                   help="BEV windows in metres for the per-range table (default: 25 50 100; none: no table)")
    p.add_argument("--range-mode", choices=RANGE_MODES, default="square",
                   help="square: |x|,|y| <= M/2 (default); radial: sqrt(x^2+y^2) <= M/2")
    p.add_argument("--missing", choices=MISSING_POLICIES, default="error",
                   help="samples without a prediction: error (default), empty (score as all-free), skip (leave out)")
    p.add_argument("--kfreq-rule", choices=KFREQ_RULES, default="objects",
                   help="small- vs large-target groups by counted objects (default) or by voxels")
    p.add_argument("--kfreq-by", choices=KFREQ_GROUPINGS, default="sample",
                   help="assign each sample (default) or each whole scene to small/large")
    p.add_argument("--compare-published", action="store_true", help="add the paper's rows to the tables")
    p.add_argument("--out", type=Path, help="folder for table files and figures")
    p.add_argument("--format", nargs="+", choices=FORMATS, metavar="FMT",
                   help=f"table files to write under --out: {' '.join(FORMATS)} (default with --out: all)")
    p.add_argument("--figures", action="store_true", help="write the per-class IoU bar chart under --out/figures")
    p.add_argument("--bev", nargs="+", default=[], metavar="TOKEN",
                   help="write a bird's-eye view of labels vs predictions of these samples under --out/figures")
    p.add_argument("--progress", action="store_true", help="show a progress bar on stderr")
    p.add_argument("--quiet", action="store_true", help="do not print the tables")
    return p


def _check_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    nuscenes = [args.occ_root, args.dataroot, args.version]
    if args.cache is not None and any(v is not None for v in nuscenes):
        parser.error("give either --cache or --occ-root/--dataroot/--version, not both")
    if args.cache is None and not all(v is not None for v in nuscenes):
        parser.error("the labels need --occ-root, --dataroot and --version (or --cache)")
    if args.grid != "nuscenes":
        parser.error(f"--grid {args.grid}: its class table is not in tacocc.classes yet; only nuscenes is scored")
    if (args.format or args.figures or args.bev) and args.out is None:
        parser.error("--format, --figures and --bev write files: give --out")
    try:
        args.ranges = list(check_ranges(args.ranges, args.range_mode))
    except ValueError as exc:
        parser.error(f"--ranges: {exc}")


def _open_source(args: argparse.Namespace, grid):
    if args.cache is not None:
        return CacheLabels(args.cache, args.split, grid)
    return NuScenesOccLabels(args.occ_root, args.dataroot, args.version, args.split, grid)


def run(args: argparse.Namespace) -> int:
    grid = nuscenes_occ_grid()
    runs = [parse_run(spec) for spec in args.pred]
    check_names(runs)
    source = _open_source(args, grid)
    unknown = sorted(set(args.bev) - set(source.tokens()))
    if unknown:
        raise DataError(None, f"--bev: {len(unknown)} tokens are not in the split, e.g. {unknown[:3]}")
    config = EvalConfig(grid=grid, ranges=tuple(args.ranges), range_mode=args.range_mode, missing=args.missing,
                        kfreq_rule=args.kfreq_rule, kfreq_by=args.kfreq_by)

    figure_dir = None if args.out is None else Path(args.out) / "figures"
    observer = None
    if args.bev:
        from .figures import save_bev

        wanted = set(args.bev)
        extent = (grid.pc_range[0], grid.pc_range[3], grid.pc_range[1], grid.pc_range[4])

        def observer(token, gt, preds):
            if token in wanted:
                save_bev(figure_dir / f"bev_{token}.png", token, gt, preds, extent)

    results = evaluate(source, runs, config, observer=observer, progress=args.progress)
    for r in results:
        for line in r.inventory.describe(r.run):
            print(f"tacocc-eval: warning: {line}", file=sys.stderr)

    tables = build_tables(results, args.range_mode, args.kfreq_rule, args.kfreq_by, args.compare_published)
    if not args.quiet:
        print(f"labels: {source.description}")
        print("\n\n".join(render_terminal(t) for t in tables))
    if args.out is not None:
        formats = args.format or list(FORMATS)
        document = results_document(results, config, source.description, tables)
        written = write_outputs(args.out, formats, tables, document)
        if args.figures:
            from .figures import save_class_iou_bars

            paper = None
            if args.compare_published:
                method = paper_method()
                paper = next(r["per_class"] for r in published_tables()["nuscenes_val"]["rows"] if r["method"] == method)
            bars = save_class_iou_bars(figure_dir / "per_class_iou.png", results, paper, f"{paper_method()} (paper)")
            written.append(bars)
        if not args.quiet:
            print(f"\nwrote {len(written)} files under {args.out}")
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_args(args, parser)
    try:
        return run(args)
    except DataError as exc:
        print(f"tacocc-eval: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
