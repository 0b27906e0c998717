"""`tacocc-train` and `tacocc-predict`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional

from ..cli_options import add_output_options, add_preset_option, formatter, output_mode
from ..errors import DataError
from ..presets import PRESETS


def _train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tacocc-train",
        description="Train TACOcc on a tacocc Parquet cache (tacocc-prep nuscenes or semantickitti). Many GPUs: "
        "torchrun --nproc-per-node N $(which tacocc-train) ... (DistributedDataParallel).",
        formatter_class=formatter(),
    )
    add_preset_option(
        p, allow_ablation=True, help="the preset (tacocc.presets), optionally with an ablation: tiny/fix_k, ..."
    )
    p.add_argument(
        "--train-preset",
        choices=tuple(PRESETS),
        default=None,
        help="training defaults of another preset (default: those of --preset)",
    )
    p.add_argument(
        "--loss-mask",
        choices=("none", "camera", "lidar"),
        default=None,
        help="Occ3D caches: supervise only the voxels the camera (or lidar) visibility mask marks, as the Occ3D "
        "baselines train (default: the preset's, none: every voxel)",
    )
    p.add_argument("--cache", type=Path, required=True, help="the cache directory")
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="run directory (config.json, checkpoints/, log.csv, training_curve.png, timing.json, tensorboard/)",
    )
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    p.add_argument("--steps", type=int, default=None, help="override the number of steps")
    p.add_argument(
        "--set",
        dest="overrides",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="override config fields: training's (lr=1e-3) or the model's, dotted "
        "(head.max_refine=8192, loss.lambda_pc=0.1)",
    )
    p.add_argument(
        "--backbone-weights",
        type=Path,
        default=None,
        help="a local torchvision ImageNet ResNet .pth (never downloaded)",
    )
    p.add_argument(
        "--tensorboard",
        choices=("auto", "on", "off"),
        default=argparse.SUPPRESS,
        help="TensorBoard event files in OUT/tensorboard beside log.csv (loss terms, learning rate, samples/s, "
        "the chosen-k histogram, pictures every image_every steps); auto, the default: when tensorboard "
        "is installed",
    )
    add_output_options(p)
    return p


def train_main(argv: Optional[List[str]] = None) -> int:
    from dataclasses import replace

    from ..presets import apply_run_overrides, model_config, train_config
    from .loop import TrainingDiverged, train
    from .tensorboard import TensorBoardUnavailable

    parser = _train_parser()
    args = parser.parse_args(argv)
    progress, report = output_mode(args)
    try:
        model_cfg = model_config(args.preset)
        train_cfg = train_config(args.train_preset or args.preset)
        overrides = list(args.overrides) + ([f"steps={args.steps}"] if args.steps else [])
        overrides += [f"tensorboard={args.tensorboard}"] if hasattr(args, "tensorboard") else []
        model_cfg, train_cfg = apply_run_overrides(model_cfg, train_cfg, overrides)
        if args.loss_mask is not None:
            model_cfg = replace(model_cfg, loss=replace(model_cfg.loss, visibility_mask=args.loss_mask))
        if args.backbone_weights:
            model_cfg = replace(model_cfg, image=replace(model_cfg.image, backbone_weights=str(args.backbone_weights)))
    except ValueError as exc:
        parser.error(str(exc))
    try:
        rows = train(
            model_cfg, train_cfg, args.cache, args.out, resume=args.resume, show_progress=progress, report=report
        )
    except (DataError, TrainingDiverged, TensorBoardUnavailable) as exc:
        print(f"tacocc-train: error: {exc}", file=sys.stderr)
        return 1
    if rows and report:
        print(f"tacocc-train: step {rows[-1]['step']}, loss {rows[-1]['loss']:.4f}; run in {args.out}")
    return 0


def predict_main(argv: Optional[List[str]] = None) -> int:
    from .predict import predict

    p = argparse.ArgumentParser(
        prog="tacocc-predict",
        description="Write the prediction files of a trained run for one split "
        "(labels, chosen-k histogram, latency, peak memory), for tacocc-eval --pred.",
        formatter_class=formatter(),
    )
    p.add_argument("--run", type=Path, required=True, help="a tacocc-train run directory")
    p.add_argument("--cache", type=Path, required=True, help="the cache to predict on")
    p.add_argument("--split", default="val", help="split of the cache")
    p.add_argument("--out", type=Path, required=True, help="directory for <token>.npz files")
    p.add_argument("--checkpoint", type=Path, default=None, help="a checkpoint file (default: the run's newest)")
    add_output_options(p)
    args = p.parse_args(argv)
    progress, report = output_mode(args)
    try:
        n = predict(args.run, args.cache, args.out, args.split, args.checkpoint, show_progress=progress)
    except DataError as exc:
        print(f"tacocc-predict: error: {exc}", file=sys.stderr)
        return 1
    if report:
        print(f"tacocc-predict: {n} predictions in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(train_main())
