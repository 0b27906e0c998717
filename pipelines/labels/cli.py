"""`tacocc-prep labels`: argument parsing and the run's report."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from tacocc.cli_options import add_output_options, formatter, output_mode

from .config import LabelConfig


def _sweeps(text: str):
    if text == "all":
        return None
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'all' or a number of sweeps, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"--sweeps must be >= 0, got {n}")
    return n


def add_parser(sub) -> None:
    d = LabelConfig()
    p = sub.add_parser(
        "labels",
        help="dense occupancy labels (SurroundOcc format) from the lidar, nuScenes-lidarseg and the boxes",
        description="For every keyframe of the chosen scenes, a SurroundOcc-format label file "
        "OUT/samples/<LIDAR_TOP file>.npy ((N, 4) uint8 x, y, z, class on 200 x 200 x 16 voxels of 0.5 m in the "
        "keyframe's lidar frame; 1..16 the classes, 0 noise) that `tacocc-prep nuscenes --occ-root OUT` reads. "
        "Per scene: every sweep's points split into static scene and objects by the annotated boxes (interpolated "
        "for sweeps as nuscenes-devkit does), the static scene aggregated in the global frame and reconstructed "
        "(open3d Poisson), each object aggregated in its box frame and placed at its keyframe pose, the unseen "
        "ground completed, and every voxel labelled by the nearest labelled point (lidarseg through the official "
        "32-to-16 merge, box classes for objects). Needs nuScenes-lidarseg in the dataroot. Rerun the same command "
        "to resume: finished scenes are verified and skipped. See docs/labels.md.",
        formatter_class=formatter(),
    )
    p.add_argument(
        "--dataroot", type=Path, required=True, help="the nuScenes dataroot (samples/, sweeps/, lidarseg/, <version>/)"
    )
    p.add_argument("--version", default="v1.0-trainval", help="table folder under the dataroot")
    p.add_argument("--out", type=Path, required=True, help="the label root OCC_ROOT (labels go to OCC_ROOT/samples/)")
    p.add_argument(
        "--split",
        "--splits",
        dest="split",
        nargs="+",
        default=None,
        metavar="NAME",
        help="split names from <dataroot>/<version>/splits.json (default: all)",
    )
    p.add_argument("--scenes", nargs="+", default=None, metavar="NAME", help="only these scenes of the chosen splits")
    p.add_argument(
        "--sweeps",
        type=_sweeps,
        default="all",
        metavar="N|all",
        help="lidar sweeps used between two keyframes (0: keyframes only)",
    )
    p.add_argument(
        "--no-mesh", action="store_true", help="voxelize the aggregated points as they are (no surface reconstruction)"
    )
    p.add_argument("--no-ground-fill", action="store_true", help="leave the ground the lidar never saw free")
    p.add_argument("--no-mirror", action="store_true", help="do not complete objects by their left-right mirror image")
    p.add_argument(
        "--box-scale", type=float, default=d.box_scale, help="grow each box by this factor to take its object's points"
    )
    p.add_argument("--box-drop", type=float, default=d.box_drop, help="lower each box's bottom by this many metres")
    p.add_argument(
        "--poisson-depth", type=int, default=d.poisson_depth, help=f"octree depth per {d.poisson_tile:.0f} m tile"
    )
    p.add_argument(
        "--visibility",
        action="store_true",
        help="also write OUT/samples/<LIDAR_TOP file>.visibility.npz: lidar-observed and camera-visible voxel masks",
    )
    p.add_argument("--workers", type=int, default=1, help="processes (scenes run in parallel)")
    p.add_argument(
        "--num-shards", type=int, default=1, help="split the scenes into this many jobs (e.g. a Slurm array)"
    )
    p.add_argument("--shard-index", type=int, default=0, help="which job this is, 0..num-shards-1")
    p.add_argument(
        "--on-error",
        choices=("stop", "skip"),
        default="stop",
        help="stop at bad input, or skip the sample and record it",
    )
    add_output_options(p)
    p.set_defaults(run=run)


def config_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> LabelConfig:
    for name in ("workers", "num_shards"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if not 0 <= args.shard_index < args.num_shards:
        parser.error(f"--shard-index must be in 0..{args.num_shards - 1}")
    try:
        return replace(
            LabelConfig(),
            sweeps=args.sweeps,
            mesh=not args.no_mesh,
            ground_fill=not args.no_ground_fill,
            mirror_objects=not args.no_mirror,
            box_scale=args.box_scale,
            box_drop=args.box_drop,
            poisson_depth=args.poisson_depth,
            visibility=args.visibility,
        )
    except ValueError as exc:
        parser.error(str(exc).replace("LabelConfig: ", ""))


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from tacocc.errors import DataError

    from ..nuscenes_reader import read_splits
    from .run import run_labels
    from .scene_reader import build_scene_tasks, missing_lidarseg_files, open_tables, read_lidarseg_table

    cfg = config_from_args(args, parser)
    if not args.dataroot.is_dir():
        parser.error(f"--dataroot {args.dataroot}: not a directory")
    try:
        lidarseg = read_lidarseg_table(args.dataroot, args.version)
        missing = missing_lidarseg_files(lidarseg)
        if missing and args.on_error == "stop":
            raise DataError(
                missing[0],
                f"lidarseg file not found ({len(missing)} of {len(lidarseg)} listed in lidarseg.json are missing)",
            )
        splits = read_splits(args.dataroot, args.version)
        nusc = open_tables(args.dataroot, args.version, without_lidarseg=bool(missing))
        index_to_name = {int(c["index"]): c["name"] for c in nusc.category if "index" in c}
        if len(index_to_name) != len(nusc.category):
            raise DataError(
                args.dataroot / args.version / "category.json",
                "every category needs its lidarseg 'index' (use the category.json of nuScenes-lidarseg)",
            )
        tasks = build_scene_tasks(
            nusc, splits, args.split, args.scenes, args.out, lidarseg, index_to_name, cfg.visibility
        )
        source = {
            "dataroot": str(args.dataroot.resolve()),
            "version": args.version,
            "splits": args.split or sorted(splits),
            "scenes": args.scenes,
        }
        result = run_labels(
            tasks,
            cfg,
            args.out,
            source,
            workers=args.workers,
            num_shards=args.num_shards,
            shard_index=args.shard_index,
            on_error=args.on_error,
            show_progress=output_mode(args)[0],
        )
    except DataError as exc:
        print(f"tacocc-prep labels: error: {exc}", file=sys.stderr)
        print(
            "finished scenes are kept; fix the input (or pass --on-error skip) and rerun the same command",
            file=sys.stderr,
        )
        return 1
    if not output_mode(args)[1]:  # --quiet: the skipped samples are warnings
        for scene, token, reason in result.skipped:
            print(f"tacocc-prep labels: warning: skipped {scene} {token}: {reason}", file=sys.stderr)
        return 0
    print(
        f"labels: {result.scenes_done} scenes labelled ({result.keyframes} keyframes), {result.scenes_reused} already "
        f"finished, in {result.seconds:.1f} s; {len(result.skipped)} skipped"
    )
    for scene, token, reason in result.skipped:
        print(f"  skipped {scene} {token}: {reason}")
    if result.stage_seconds:
        total = sum(result.stage_seconds.values())
        print(
            "  seconds per stage: "
            + ", ".join(f"{k} {v:.1f}" for k, v in result.stage_seconds.items())
            + f" (of {total:.1f})"
        )
    if result.manifest is None:
        print("labels: other jobs' scenes are not finished yet; the last job to finish writes labels_manifest.json")
    else:
        print(f"labels: manifest {args.out / 'labels_manifest.json'}: {result.manifest['counts']}")
    return 0
