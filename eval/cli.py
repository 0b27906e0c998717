"""tacocc-eval: score prediction folders against occupancy labels and print the paper's tables.

Each benchmark is scored as its official evaluator scores it (docs/evaluation.md): nuScenes with
SurroundOcc labels, SemanticKITTI as semantic-kitti-api's evaluate_completion.py, Occ3D-nuScenes as the
challenge's Metric_mIoU. All sum their counts over the whole split and leave ignored voxels out (255;
KITTI's invalid voxels; Occ3D's voxels outside --mask); geometry (completion) IoU is occupied vs free;
mIoU is the mean IoU of the semantic classes: 1..16 for nuScenes, 1..19 for SemanticKITTI (an absent
class counts 0), others and the 16 classes for Occ3D.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional

from tacocc.cli_options import add_output_options, formatter, output_mode
from tacocc.errors import DataError
from tacocc.labelsets import LABELSETS, labelset_by_name
from tacocc.occ3d import MASKS

from .evaluate import EvalConfig
from .kfreq import KFREQ_GROUPINGS, KFREQ_RULES
from .labels import CacheLabels, NuScenesOccLabels, SemanticKittiLabels
from .metrics import ABSENT_CLASSES
from .ranges import RANGE_MODES, check_ranges
from .render import FORMATS
from .report import print_tables, score_runs, write_report
from .runs import MISSING_POLICIES, check_names, parse_run

GRIDS = tuple(LABELSETS)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tacocc-eval", description=__doc__, formatter_class=formatter(raw_description=True)
    )
    p.add_argument(
        "--pred",
        action="append",
        required=True,
        metavar="[NAME=]DIR",
        help="a folder of <token>.npz prediction files (docs/prediction_format.md); repeat to put runs "
        "side by side (the first is the baseline of the deltas); NAME defaults to the folder name",
    )
    src = p.add_argument_group("labels (one source)")
    src.add_argument("--occ-root", type=Path, help="SurroundOcc labels: <occ-root>/samples/<lidar file>.npy")
    src.add_argument(
        "--dataroot", type=Path, help="nuScenes dataroot holding <version>/{scene,sample,sample_data}.json"
    )
    src.add_argument("--version", help="nuScenes version folder, e.g. v1.0-trainval")
    src.add_argument(
        "--split",
        default="val",
        help="a split of <dataroot>/<version>/splits.json, or 'all' for every scene (default: val)",
    )
    src.add_argument(
        "--cache",
        type=Path,
        help="a tacocc Parquet cache (tacocc-prep nuscenes|semantickitti --out); labels and scenes from it",
    )
    src.add_argument("--kitti-root", type=Path, help="a SemanticKITTI root: sequences/XX/voxels/*.label + *.invalid")
    src.add_argument(
        "--split-file",
        type=Path,
        help="with --kitti-root: JSON {split: [sequences]} (default: the SSC benchmark's, val = 08)",
    )
    src.add_argument(
        "--sequences", nargs="+", metavar="XX", help="with --kitti-root: these sequences instead of --split"
    )
    src.add_argument(
        "--occ3d-root",
        type=Path,
        metavar="DIR",
        help="Occ3D-nuScenes labels: DIR holds gts/<scene>/<token>/labels.npz and annotations.json (its "
        "<split>_split lists give --split; or add --dataroot and --version for splits.json)",
    )
    p.add_argument(
        "--mask",
        choices=MASKS,
        default=None,
        help="Occ3D labels: score the voxels the cameras observe (camera, the challenge's and the default), the "
        "accumulated lidar observes (lidar), or every voxel (none)",
    )
    p.add_argument(
        "--grid",
        choices=GRIDS,
        default=None,
        help="label set and grid: nuscenes (200x200x16, 17 classes), occ3d (200x200x16 in the ego frame, 18 "
        "classes) or semantickitti (256x256x32, 20 classes); default: the cache's, occ3d with "
        "--occ3d-root, semantickitti with --kitti-root, else nuscenes",
    )
    p.add_argument(
        "--absent-classes",
        choices=ABSENT_CLASSES,
        default=None,
        help="a class in neither labels nor predictions: zero counts it as IoU 0 in the mean (default for "
        "semantickitti, as the SSC benchmark), skip leaves it out (default for nuscenes and occ3d)",
    )
    p.add_argument(
        "--ranges",
        type=float,
        nargs="*",
        default=None,
        metavar="M",
        help="BEV windows in metres for the per-range table (default: 25 50 100 for nuScenes, none for "
        "SemanticKITTI; give none to drop the table)",
    )
    p.add_argument(
        "--range-mode",
        choices=RANGE_MODES,
        default="square",
        help="square: |x|,|y| <= M/2 (default); radial: sqrt(x^2+y^2) <= M/2",
    )
    p.add_argument(
        "--missing",
        choices=MISSING_POLICIES,
        default="error",
        help="samples without a prediction: error (default), empty (score as all-free), skip (leave out)",
    )
    p.add_argument(
        "--kfreq-rule",
        choices=KFREQ_RULES,
        default="objects",
        help="small- vs large-target groups by counted objects (default) or by voxels",
    )
    p.add_argument(
        "--kfreq-by",
        choices=KFREQ_GROUPINGS,
        default="sample",
        help="assign each sample (default) or each whole scene to small/large",
    )
    p.add_argument("--compare-published", action="store_true", help="add the paper's rows to the tables")
    p.add_argument("--out", type=Path, help="folder for table files and figures")
    p.add_argument(
        "--format",
        nargs="+",
        choices=FORMATS,
        metavar="FMT",
        help=f"table files to write under --out: {' '.join(FORMATS)} (default with --out: all)",
    )
    p.add_argument("--figures", action="store_true", help="write the per-class IoU bar chart under --out/figures")
    p.add_argument(
        "--bev",
        nargs="+",
        default=[],
        metavar="TOKEN",
        help="write a bird's-eye view of labels vs predictions of these samples under --out/figures",
    )
    add_output_options(p)
    return p


def _check_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    nuscenes = [args.occ_root, args.dataroot, args.version]
    occ3d = args.occ3d_root is not None
    given = [
        name
        for name, on in (
            ("--cache", args.cache is not None),
            ("--kitti-root", args.kitti_root is not None),
            ("--occ3d-root", occ3d),
            ("--occ-root/--dataroot/--version", not occ3d and any(v is not None for v in nuscenes)),
        )
        if on
    ]
    if len(given) > 1:
        parser.error(f"give one label source, not {' and '.join(given)}")
    if not given or (given == ["--occ-root/--dataroot/--version"] and not all(v is not None for v in nuscenes)):
        parser.error(
            "the labels need --cache, --kitti-root, --occ3d-root, or all of --occ-root, --dataroot and --version"
        )
    if occ3d and (args.occ_root is not None or (args.dataroot is None) != (args.version is None)):
        parser.error("--occ3d-root goes with neither --occ-root nor only one of --dataroot and --version")
    if occ3d and args.grid not in (None, "occ3d"):
        parser.error("--occ3d-root holds Occ3D-nuScenes labels: --grid occ3d")
    if args.mask is not None and (args.kitti_root is not None or args.occ_root is not None):
        parser.error("--mask applies to Occ3D labels (--occ3d-root, or a cache built from them)")
    if (args.split_file or args.sequences) and args.kitti_root is None:
        parser.error("--split-file and --sequences go with --kitti-root")
    if args.kitti_root is not None and args.grid not in (None, "semantickitti"):
        parser.error("--kitti-root holds SemanticKITTI labels: --grid semantickitti")
    if nuscenes[0] is not None and args.grid not in (None, "nuscenes"):
        parser.error("--occ-root holds SurroundOcc (nuScenes) labels: --grid nuscenes")
    if (args.format or args.figures or args.bev) and args.out is None:
        parser.error("--format, --figures and --bev write files: give --out")
    if args.ranges is not None:
        try:
            args.ranges = list(check_ranges(args.ranges, args.range_mode))
        except ValueError as exc:
            parser.error(f"--ranges: {exc}")


def _open_source(args: argparse.Namespace):
    """The label source and its label set (the cache says which it holds; --grid must agree)."""
    if args.cache is not None:
        from tacocc.cache.manifest import read_manifest

        name = read_manifest(args.cache).get("labelset", "nuscenes")
        if args.grid is not None and args.grid != name:
            raise DataError(args.cache, f"the cache holds {name} labels, not --grid {args.grid}")
        labelset = labelset_by_name(name)
        if args.mask is not None and name != "occ3d":
            raise DataError(args.cache, f"--mask: the cache holds {name} labels, which carry no visibility masks")
        return CacheLabels(
            args.cache, args.split, labelset.grid, (args.mask or "camera") if name == "occ3d" else "none"
        ), labelset
    if args.occ3d_root is not None:
        from .occ3d import Occ3DLabels

        return (
            Occ3DLabels(args.occ3d_root, args.split, args.mask or "camera", args.dataroot, args.version),
            labelset_by_name("occ3d"),
        )
    if args.kitti_root is not None:
        return SemanticKittiLabels(args.kitti_root, args.split, args.split_file, args.sequences), labelset_by_name(
            "semantickitti"
        )
    labelset = labelset_by_name("nuscenes")
    return NuScenesOccLabels(args.occ_root, args.dataroot, args.version, args.split, labelset.grid), labelset


def run(args: argparse.Namespace) -> int:
    runs = [parse_run(spec) for spec in args.pred]
    check_names(runs)
    source, labelset = _open_source(args)
    grid = labelset.grid
    if args.ranges is None:
        args.ranges = (
            list(check_ranges(list(labelset.default_ranges), args.range_mode)) if labelset.default_ranges else []
        )
    unknown = sorted(set(args.bev) - set(source.tokens()))
    if unknown:
        raise DataError(None, f"--bev: {len(unknown)} tokens are not in the split, e.g. {unknown[:3]}")
    absent = args.absent_classes or ("zero" if labelset.name == "semantickitti" else "skip")
    reader = {}
    if labelset.name == "occ3d":
        from tacocc.occ3d import read_occ3d_prediction

        reader = {"read_prediction": read_occ3d_prediction}  # the challenge's format and tacocc's
    config = EvalConfig(
        grid=grid,
        ranges=tuple(args.ranges),
        range_mode=args.range_mode,
        missing=args.missing,
        kfreq_rule=args.kfreq_rule,
        kfreq_by=args.kfreq_by,
        labelset=labelset,
        absent_classes=absent,
        **reader,
    )

    figure_dir = None if args.out is None else Path(args.out) / "figures"
    observer = None
    if args.bev:
        from .figures import save_bev, save_masked_bev

        wanted = set(args.bev)
        extent = (grid.pc_range[0], grid.pc_range[3], grid.pc_range[1], grid.pc_range[4])

        def observer(token, gt, preds):
            if token not in wanted:
                return
            if labelset.name == "occ3d":  # labels and predictions in full, the voxels outside the mask shaded
                labels, mask = source.unmasked(token)
                save_masked_bev(
                    figure_dir / f"bev_{token}.png", token, labels, mask, preds, extent, labelset, args.mask or "camera"
                )
            else:
                save_bev(figure_dir / f"bev_{token}.png", token, gt, preds, extent, labelset)

    progress, report = output_mode(args)
    results, tables = score_runs(source, runs, config, args.compare_published, observer, progress)
    for r in results:
        for line in r.inventory.describe(r.run):
            print(f"tacocc-eval: warning: {line}", file=sys.stderr)
    if report:
        print_tables(source.description, tables)
    if args.out is not None:
        written = write_report(
            args.out,
            args.format or list(FORMATS),
            results,
            config,
            source.description,
            tables,
            args.figures,
            args.compare_published,
        )
        if report:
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
