"""`tacocc-prep nuscenes`, `tacocc-prep semantickitti` and `tacocc-prep merge`: argument parsing for the cache builder."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from tacocc.cli_options import add_output_options, add_preset_option, formatter, image_size, output_mode

from .prep_config import for_preset, presets_for


def add_parsers(sub) -> None:
    p = sub.add_parser(
        "nuscenes",
        help="build the Parquet cache from a nuScenes dataroot and SurroundOcc (or Occ3D-nuScenes) labels",
        description="For every keyframe of the chosen splits: the keyframe and 9 previous lidar sweeps in the keyframe's "
        "lidar frame, denoised and voxelized; the six images resized with their intrinsics, lidar-to-image matrices and "
        "unsupervised sky masks; the SurroundOcc labels (noise -> 255). With --occ3d-root instead: Occ3D-nuScenes labels "
        "and their lidar and camera visibility masks, and points, voxels and matrices in the ego frame of Occ3D's grid. "
        "Written as zstd Parquet shards with a manifest. Rerun the same command to resume: finished shards are verified "
        "and skipped.",
        formatter_class=formatter(),
    )
    p.add_argument(
        "--dataroot", type=Path, required=True, help="the nuScenes dataroot (holds samples/, sweeps/, <version>/)"
    )
    p.add_argument("--version", default="v1.0-trainval", help="table folder under the dataroot")
    labels = p.add_mutually_exclusive_group(required=True)
    labels.add_argument("--occ-root", type=Path, help="SurroundOcc labels: <occ-root>/samples/<lidar file>.npy")
    labels.add_argument(
        "--occ3d-root",
        type=Path,
        help="Occ3D-nuScenes labels: <occ3d-root>/gts/<scene>/<token>/labels.npz "
        "(its annotations.json gives the splits when splits.json is absent)",
    )
    p.add_argument("--out", type=Path, required=True, help="cache directory")
    _add_split_option(p, "split names from <dataroot>/<version>/splits.json (default: all)")
    add_preset_option(
        p,
        "tiny",
        presets_for(("nuscenes", "occ3d")),
        help="the model preset the cache is for: its image size and shard size (tacocc.presets)",
    )
    p.add_argument(
        "--image-size", type=image_size, default=None, metavar="WxH", help="override the preset's image size"
    )
    p.add_argument("--samples-per-shard", type=int, default=None, help="override the preset's shard size")
    _add_job_options(p)
    p.set_defaults(run=run_nuscenes)

    k = sub.add_parser(
        "semantickitti",
        help="build the Parquet cache from a SemanticKITTI SSC root (sequences/XX/...)",
        description="For every frame with voxel data (voxels/NNNNNN.bin|.label, every 5th scan): the velodyne scan "
        "(and --sweeps - 1 previous scans, through poses.txt) denoised and voxelized; image_2 resized with K and "
        "lidar-to-image from calib.txt (P2, Tr) and an unsupervised sky mask; the SSC labels remapped to the 20 classes "
        "(unlabelled and invalid voxels -> 255). Frames without .label (the test set) are cached without labels. "
        "Same shards, manifest, resume and fault handling as `tacocc-prep nuscenes`.",
        formatter_class=formatter(),
    )
    k.add_argument(
        "--kitti-root",
        "--root",
        dest="kitti_root",
        type=Path,
        required=True,
        help="the SemanticKITTI root (holds sequences/)",
    )
    k.add_argument("--out", type=Path, required=True, help="cache directory")
    k.add_argument(
        "--sequences", nargs="+", default=None, metavar="XX", help="only these sequences (default: all of the splits)"
    )
    _add_split_option(k, "only these splits (default: all)")
    k.add_argument(
        "--split-file",
        type=Path,
        default=None,
        help="JSON {split: [sequences]} (default: the SSC benchmark's: train 00-07 09 10, val 08, test 11-21)",
    )
    add_preset_option(
        k,
        "kitti",
        presets_for(("semantickitti",)),
        help="the model preset the cache is for: its image size and shard size (tacocc.presets)",
    )
    k.add_argument(
        "--scans",
        type=int,
        default=1,
        help="lidar scans aggregated into each frame, its own included (1: the SSC benchmark's single scan)",
    )
    k.add_argument("--sweeps", dest="scans", type=int, default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # older name
    k.add_argument(
        "--image-size", type=image_size, default=None, metavar="WxH", help="override the preset's image size"
    )
    k.add_argument("--samples-per-shard", type=int, default=None, help="override the preset's shard size")
    _add_job_options(k)
    k.set_defaults(run=run_semantickitti)

    m = sub.add_parser(
        "merge", help="write manifest.json once every planned shard of a cache is finished", formatter_class=formatter()
    )
    m.add_argument("--out", type=Path, required=True, help="cache directory")
    m.set_defaults(run=run_merge)


def _add_job_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=1, help="processes")
    p.add_argument("--num-shards", type=int, default=1, help="split the work into this many jobs (e.g. a Slurm array)")
    p.add_argument("--shard-index", type=int, default=0, help="which job this is, 0..num-shards-1")
    p.add_argument(
        "--on-error", choices=("stop", "skip"), default="stop", help="stop at a bad sample, or skip and record it"
    )
    add_output_options(p)


def _add_split_option(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--split", "--splits", dest="split", nargs="+", default=None, metavar="NAME", help=help)


def _config(args: argparse.Namespace, parser: argparse.ArgumentParser, **lidar):
    """The preset with the command line's overrides; bad values are argument errors."""
    for name in ("workers", "num_shards"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if not 0 <= args.shard_index < args.num_shards:
        parser.error(f"--shard-index must be in 0..{args.num_shards - 1}")
    cfg = for_preset(args.preset)
    try:
        if args.image_size:
            cfg = replace(cfg, image_height=args.image_size[0], image_width=args.image_size[1])
        if args.samples_per_shard:
            cfg = replace(cfg, samples_per_shard=args.samples_per_shard)
        if lidar:
            cfg = replace(cfg, lidar=replace(cfg.lidar, **lidar))
    except ValueError as exc:
        parser.error(str(exc))
    return cfg


def _report(command: str, args: argparse.Namespace, run) -> int:
    """Run the prep and print its outcome; a DataError is one line naming the file and sample."""
    import sys

    from tacocc.errors import DataError

    from .prep import PrepFailed

    try:
        result = run()
    except (DataError, PrepFailed) as exc:
        print(f"tacocc-prep {command}: error: {exc}", file=sys.stderr)
        print(
            "finished shards are kept; fix the input (or pass --on-error skip) and rerun the same command",
            file=sys.stderr,
        )
        return 1
    if not output_mode(args)[1]:  # --quiet: the skipped samples are warnings
        for s in result.skipped:
            print(f"tacocc-prep {command}: warning: skipped {s.token}: {s.reason}", file=sys.stderr)
        return 0
    rate = result.samples / result.seconds if result.seconds > 0 else float("nan")
    print(
        f"prep: {result.written} shards written, {result.reused} already finished, {result.samples} samples "
        f"in {result.seconds:.1f} s ({rate:.2f} samples/s), {len(result.skipped)} skipped"
    )
    for s in result.skipped:
        print(f"  skipped {s.token}: {s.reason}")
    if result.manifest is None:
        print("prep: other jobs' shards are not finished yet; the last job to finish writes manifest.json")
    else:
        print(f"prep: manifest {args.out / 'manifest.json'}: {result.manifest['counts']}")
    return 0


def run_semantickitti(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from .prep import run_prep
    from .semantickitti_reader import build_kitti_tasks, read_split_file

    if args.scans < 1:
        parser.error("--scans must be >= 1")
    cfg = _config(args, parser, nsweeps=args.scans)
    if not (args.kitti_root / "sequences").is_dir():
        parser.error(f"--kitti-root {args.kitti_root}: no sequences/ folder in it")

    def run():
        splits = read_split_file(args.split_file)
        tasks = build_kitti_tasks(args.kitti_root, splits, args.split, args.sequences, cfg.lidar.nsweeps)
        source = {
            "root": str(args.kitti_root.resolve()),
            "splits": splits,
            "sequences": args.sequences,
            "split_file": None if args.split_file is None else str(args.split_file.resolve()),
        }
        return run_prep(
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

    return _report("semantickitti", args, run)


def run_nuscenes(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from .nuscenes_reader import build_tasks, open_nuscenes, read_splits
    from .prep import run_prep

    cfg = _config(args, parser)
    if not args.dataroot.is_dir():
        parser.error(f"--dataroot {args.dataroot}: not a directory")
    labels_root = args.occ3d_root if args.occ3d_root is not None else args.occ_root
    if not labels_root.is_dir():
        parser.error(f"--{'occ3d' if args.occ3d_root is not None else 'occ'}-root {labels_root}: not a directory")
    if cfg.labelset == "occ3d" and args.occ3d_root is None:
        parser.error(f"--preset {args.preset} is for Occ3D-nuScenes labels: give --occ3d-root")
    if args.occ3d_root is not None and cfg.labelset != "occ3d":
        from .prep_config import occ3d

        cfg = occ3d(cfg)  # a nuScenes preset's images and shards with Occ3D's labels and frame

    def run():
        occ3d_root = None
        if args.occ3d_root is not None:
            from tacocc.occ3d import read_annotations, resolve_root

            occ3d_root = resolve_root(args.occ3d_root)
        ann = read_annotations(occ3d_root) if occ3d_root is not None else None
        if ann and ann["splits"] and not (args.dataroot / args.version / "splits.json").is_file():
            splits = ann["splits"]  # an Occ3D release's annotations.json, when the dataroot has no splits.json
        else:
            splits = read_splits(args.dataroot, args.version)
        nusc = open_nuscenes(args.dataroot, args.version)
        tasks = build_tasks(nusc, splits, args.split, args.occ_root, cfg.lidar.nsweeps, occ3d_root)
        source = {
            "dataroot": str(args.dataroot.resolve()),
            "version": args.version,
            "splits": args.split or sorted(splits),
        }
        if occ3d_root is not None:
            source["occ3d_root"] = str(occ3d_root.resolve())
        else:
            source["occ_root"] = str(args.occ_root.resolve())
        return run_prep(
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

    return _report("nuscenes", args, run)


def run_merge(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from tacocc.cache.manifest import merge_manifest
    from tacocc.errors import DataError

    try:
        manifest = merge_manifest(args.out)
    except DataError as exc:
        parser.exit(1, f"tacocc-prep merge: error: {exc}\n")
    if manifest is None:
        parser.exit(1, f"tacocc-prep merge: {args.out}: some planned shards are not finished; rerun their jobs\n")
    print(f"wrote {args.out / 'manifest.json'}: {manifest['counts']}")
    return 0
