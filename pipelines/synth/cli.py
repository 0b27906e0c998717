"""`tacocc-prep synth`: write a synthetic world in the exact nuScenes layout."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from ..argtypes import image_size
from .config import FILL_MODES, LIGHTINGS, SynthConfig


def add_parser(sub) -> None:
    d = SynthConfig()
    p = sub.add_parser(
        "synth",
        help="write a synthetic dataset in the nuScenes layout (with SurroundOcc-style labels)",
        description="Write a procedural street world as a nuScenes dataset (v1.0 tables, samples/, sweeps/, maps/), "
        "SurroundOcc-style occupancy labels, and hidden ground truth (per-pixel class and depth, lidar noise flags).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, help="output directory (nuscenes/, occupancy/, ground_truth/)")
    p.add_argument("--scenes", type=int, default=d.scenes, help="number of scenes")
    p.add_argument("--frames", type=int, default=d.frames, help="keyframes per scene (2 Hz)")
    p.add_argument("--sweeps", type=int, default=d.sweeps, help="lidar sweeps before each keyframe (20 Hz; 9 as in nuScenes)")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed; the same seed gives identical bytes")
    p.add_argument("--image-size", type=image_size, default=(d.image_width, d.image_height), metavar="WxH", help="camera image size")
    p.add_argument("--version", default=d.version, help="nuScenes version folder name")
    p.add_argument("--val-scenes", type=int, default=d.val_scenes, help="the last N scenes form the val split")
    p.add_argument("--fill", choices=FILL_MODES, default=d.fill, help="which solid interiors the labels fill")
    p.add_argument("--lighting", choices=("cycle",) + LIGHTINGS, default=d.lighting, help="lighting of every scene (cycle: day, dusk, day, night)")
    p.add_argument("--noise-rate", type=float, default=d.noise_rate, help="fraction of lidar rays turned into spurious returns (<0: by weather)")
    p.add_argument("--no-ego-returns", action="store_true", help="no lidar returns from the ego's own body")
    p.add_argument("--workers", type=int, default=d.workers, help="processes (scenes run in parallel)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty directory that holds something else")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from .generate import generate
    from .summary import format_summary

    w, h = args.image_size
    try:
        cfg = SynthConfig(
            scenes=args.scenes, frames=args.frames, seed=args.seed, image_width=w, image_height=h, sweeps=args.sweeps,
            version=args.version, val_scenes=args.val_scenes, fill=args.fill, lighting=args.lighting,
            noise_rate=args.noise_rate, ego_returns=not args.no_ego_returns, workers=args.workers,
        )
    except ValueError as exc:
        parser.error(str(exc))
    t0 = time.perf_counter()
    try:
        generate(cfg, args.out, overwrite=args.overwrite, show_progress=not args.quiet)
    except ValueError as exc:
        parser.exit(2, f"tacocc-prep synth: error: {exc}\n")
    print(f"wrote {args.out} in {time.perf_counter() - t0:.1f} s")
    if not args.quiet:
        print(format_summary(args.out))
    return 0
