"""`tacocc-prep synth`: write a synthetic world in the exact nuScenes layout, or the SemanticKITTI one."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from tacocc.cli_options import add_output_options, formatter, image_size, output_mode

from .config import FILL_MODES, LIGHTINGS, SynthConfig
from .semantickitti.config import KittiSynthConfig

LAYOUTS = ("nuscenes", "semantickitti")
# Options of one layout only; their defaults are SUPPRESSed so that giving one to the other layout is an error.
_NUSCENES_ONLY = ("sweeps", "version", "occ3d")
_KITTI_ONLY = ("azimuth_step",)


def add_parser(sub) -> None:
    d = SynthConfig()
    k = KittiSynthConfig()
    p = sub.add_parser(
        "synth",
        help="write a synthetic dataset in the nuScenes layout (with SurroundOcc-style labels) or the SemanticKITTI layout",
        description="Write a procedural street world as a nuScenes dataset (v1.0 tables, samples/, sweeps/, maps/), "
        "SurroundOcc-style occupancy labels, and hidden ground truth (per-pixel class and depth, lidar noise flags); "
        "or, with --layout semantickitti, the same kind of world as SemanticKITTI SSC sequences (velodyne/, image_2/, "
        "calib.txt, poses.txt, times.txt, voxels/) with hidden ground truth beside them.",
        formatter_class=formatter(),
    )
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="output directory (nuscenes/, occupancy/, ground_truth/; or semantickitti/, semantickitti_truth/)",
    )
    p.add_argument("--layout", choices=LAYOUTS, default="nuscenes", help="which dataset layout to write")
    p.add_argument(
        "--scenes", type=int, default=d.scenes, help="number of scenes (semantickitti: sequences 00, 01, ...)"
    )
    p.add_argument(
        "--frames",
        type=int,
        default=d.frames,
        help="keyframes per scene (2 Hz; semantickitti: labelled frames, 5 velodyne scans apart)",
    )
    p.add_argument(
        "--sweeps",
        type=int,
        default=argparse.SUPPRESS,
        help=f"nuscenes only: lidar sweeps between two keyframes and before the first (20 Hz lidar, 2 Hz "
        f"keyframes: 9 as in nuScenes) (default: {d.sweeps})",
    )
    p.add_argument("--seed", type=int, default=d.seed, help="random seed; the same seed gives identical bytes")
    p.add_argument(
        "--image-size",
        type=image_size,
        default=argparse.SUPPRESS,
        metavar="WxH",
        help=f"camera image size (default: {d.image_width}x{d.image_height}; semantickitti "
        f"{k.image_width}x{k.image_height})",
    )
    p.add_argument(
        "--version", default=argparse.SUPPRESS, help=f"nuscenes only: version folder name (default: {d.version})"
    )
    p.add_argument(
        "--val-scenes",
        type=int,
        default=d.val_scenes,
        help="the last N scenes (before any test scenes) form the val split",
    )
    p.add_argument(
        "--test-scenes",
        type=int,
        default=0,
        help="semantickitti only: the last N scenes form the test split (no .label/.invalid/.occluded)",
    )
    p.add_argument(
        "--azimuth-step",
        type=float,
        default=argparse.SUPPRESS,
        help=f"semantickitti only: degrees between the HDL-64E's columns (default: {k.azimuth_step_deg})",
    )
    p.add_argument("--fill", choices=FILL_MODES, default=d.fill, help="which solid interiors the labels fill")
    p.add_argument(
        "--lighting",
        choices=("cycle",) + LIGHTINGS,
        default=d.lighting,
        help="lighting of every scene (cycle: day, dusk, day, night)",
    )
    p.add_argument(
        "--noise-rate",
        type=float,
        default=d.noise_rate,
        help="fraction of lidar rays turned into spurious returns (<0: by weather)",
    )
    p.add_argument("--no-ego-returns", action="store_true", help="no lidar returns from the ego's own body")
    p.add_argument(
        "--occ3d",
        action="store_true",
        default=argparse.SUPPRESS,
        help="nuscenes only: also write Occ3D-nuScenes labels (occ3d/gts/<scene>/<token>/labels.npz with "
        "lidar and camera visibility masks by ray casting, and occ3d/annotations.json)",
    )
    p.add_argument("--workers", type=int, default=d.workers, help="processes (scenes run in parallel)")
    p.add_argument(
        "--overwrite", action="store_true", help="write into a non-empty directory that holds something else"
    )
    add_output_options(p)
    p.set_defaults(run=run)


def _option(name: str) -> str:
    return "--" + name.replace("_", "-")


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.layout == "semantickitti":
        return _run_semantickitti(args, parser)
    from .nuscenes.summary import format_summary
    from .nuscenes.write import generate

    d = SynthConfig()
    for name in _KITTI_ONLY:
        if hasattr(args, name):
            parser.error(f"{_option(name)} applies to --layout semantickitti only")
    if args.test_scenes:
        parser.error("--test-scenes applies to --layout semantickitti only (nuScenes splits are train / val)")
    h, w = getattr(args, "image_size", (d.image_height, d.image_width))
    try:
        cfg = SynthConfig(
            scenes=args.scenes,
            frames=args.frames,
            seed=args.seed,
            image_width=w,
            image_height=h,
            sweeps=getattr(args, "sweeps", d.sweeps),
            version=getattr(args, "version", d.version),
            val_scenes=args.val_scenes,
            fill=args.fill,
            lighting=args.lighting,
            noise_rate=args.noise_rate,
            ego_returns=not args.no_ego_returns,
            workers=args.workers,
            occ3d=getattr(args, "occ3d", False),
        )
    except ValueError as exc:
        parser.error(str(exc))
    return _generate_and_report(generate, format_summary, cfg, args, parser)


def _run_semantickitti(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from .semantickitti.summary import format_summary
    from .semantickitti.write import generate

    k = KittiSynthConfig()
    for name in _NUSCENES_ONLY:
        if hasattr(args, name):
            parser.error(f"{_option(name)} applies to --layout nuscenes only")
    h, w = getattr(args, "image_size", (k.image_height, k.image_width))
    try:
        cfg = KittiSynthConfig(
            scenes=args.scenes,
            frames=args.frames,
            seed=args.seed,
            image_width=w,
            image_height=h,
            val_scenes=args.val_scenes,
            test_scenes=args.test_scenes,
            fill=args.fill,
            lighting=args.lighting,
            noise_rate=args.noise_rate,
            ego_returns=not args.no_ego_returns,
            azimuth_step_deg=getattr(args, "azimuth_step", k.azimuth_step_deg),
            workers=args.workers,
        )
    except ValueError as exc:
        parser.error(str(exc))
    return _generate_and_report(generate, format_summary, cfg, args, parser)


def _generate_and_report(generate, summary, cfg, args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Run one layout's generator; a bad --out is an error line, the summary follows unless --quiet."""
    t0 = time.perf_counter()
    progress, report = output_mode(args)
    try:
        generate(cfg, args.out, overwrite=args.overwrite, show_progress=progress)
    except ValueError as exc:
        parser.exit(2, f"tacocc-prep synth: error: {exc}\n")
    if report:
        print(f"wrote {args.out} in {time.perf_counter() - t0:.1f} s")
        print(summary(args.out))
    return 0
