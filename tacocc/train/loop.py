"""The training loop behind `tacocc-train`.

One process, or many under ``torchrun`` (DistributedDataParallel; gloo on CPU, nccl on CUDA). The data
order is a function of (seed, step) (`data.py`), checkpoints carry the RNG states, so ``--resume``
continues exactly. A NaN or inf loss stops the run at that step, before the optimiser touches the
weights, and the last good checkpoint stays the newest one.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Set

import numpy as np
import torch

from ..cache.dataset import CacheDataset, cached_voxel_grid
from ..cache.manifest import read_manifest, rebuild_command
from ..errors import DataError
from ..io import write_text_atomic
from ..model.batch import collate
from ..model.config import TACOccConfig
from ..model.objective import class_weights_from_label_counts, training_loss
from ..model.tacocc import TACOcc
from ..presets import PRESET_FOR_LABELSET, PRESETS
from .checkpoint import latest_checkpoint, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .columns import training_columns
from .config import TrainConfig
from .data import StepBatchSampler
from .tensorboard import open_tensorboard
from .timing import StepTimer

LOG_FIELDS = ("step", "loss", "occ", "ce", "lovasz", "coarse_ce", "coarse_lovasz", "pc", "rgb", "lr", "samples_per_s")


class TrainingDiverged(RuntimeError):
    """The loss became NaN or inf; the message names the step."""


@dataclass
class Dist:
    rank: int = 0
    world_size: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> Dist:
    """From torchrun's environment (WORLD_SIZE, RANK); a single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size())


def check_cache(cache_dir: Path, cfg: TACOccConfig, cached_voxels: bool = True) -> dict:
    """The manifest, after checking the cache was built for this model (image size, label grid and, when the
    lidar branch is to take the cached voxels, their grid)."""
    manifest = read_manifest(cache_dir)
    built = manifest["config"]
    want_hw = tuple(cfg.image.image_size)
    have_hw = (built["image_height"], built["image_width"])
    problems = []
    have_set = manifest.get("labelset", "nuscenes")
    if have_set != cfg.labelset:
        problems.append(
            f"its labels are {have_set}, the {cfg.name} model predicts {cfg.labelset} classes "
            f"(use a {have_set} preset, e.g. --preset {PRESET_FOR_LABELSET.get(have_set, 'tiny')})"
        )
    if cfg.loss.visibility_mask != "none" and have_set != "occ3d":
        problems.append(
            f"the loss is restricted to {cfg.loss.visibility_mask}-visible voxels, but {have_set} labels carry "
            "no visibility masks (build the cache with tacocc-prep nuscenes --occ3d-root, or --loss-mask none)"
        )
    if have_hw != want_hw:
        problems.append(
            f"images are {have_hw[1]}x{have_hw[0]}, the {cfg.name} model takes {want_hw[1]}x{want_hw[0]} "
            f"(rebuild with tacocc-prep nuscenes --image-size {want_hw[1]}x{want_hw[0]})"
        )
    if tuple(built["label_range"]) != tuple(cfg.pc_range) or tuple(built["label_voxel"]) != tuple(cfg.label_voxel):
        problems.append(
            f"labels cover {built['label_range']} at {built['label_voxel']}, the model predicts {cfg.pc_range} at {cfg.label_voxel}"
        )
    if cached_voxels:
        problem = _voxel_grid_problem(manifest, cfg, Path(cache_dir))
        if problem:
            problems.append(problem)
    if problems:
        raise DataError(
            Path(cache_dir) / "manifest.json", "cache built with an incompatible config: " + "; ".join(problems)
        )
    return manifest


def _voxel_grid_problem(manifest: dict, cfg: TACOccConfig, cache_dir: Path) -> Optional[str]:
    """Why the cached voxels are not the lidar branch's input (None when they are), and what to rebuild."""
    want = cfg.lidar.input_grid
    have = cached_voxel_grid(manifest)
    if have == want:
        return None
    built = manifest["config"]
    cap = built.get("max_points_per_voxel")
    what = (
        f"lidar voxels average at most {cap} points each"
        if cap is not None
        else f"lidar voxels are {tuple(built['voxel_size'])} m over {tuple(built['voxel_range'])}"
    )
    wanted = f"the {cfg.name} model's lidar branch takes {want.voxel_size} m over {want.pc_range}, every point"
    preset = next(
        (
            p.name
            for p in PRESETS.values()
            if p.lidar_grid == want and p.labelset == manifest.get("labelset", cfg.labelset)
        ),
        None,
    )
    fix = f"rebuild with {rebuild_command(manifest, cache_dir, preset)}, or " if preset else ""
    return f"{what}, {wanted} ({fix}train from the points with --set cached_voxels=false)"


def split_class_counts(dataset: CacheDataset, num_classes: int) -> torch.Tensor:
    """(C,) voxel counts per class over the dataset (from the cache's per-sample label_counts)."""
    light = CacheDataset(dataset.cache_dir, split=None, columns=("sample_token", "label_counts"))
    wanted = set(dataset.tokens)
    total = np.zeros(num_classes + 1, np.int64)
    for i, tok in enumerate(light.tokens):
        if tok in wanted:
            counts = light[i]["label_counts"]
            if len(counts) != num_classes + 1:
                raise DataError(
                    dataset.cache_dir, f"sample {tok}: {len(counts) - 1} label classes, the model has {num_classes}"
                )
            total += counts
    return torch.from_numpy(total[:num_classes])


def lr_lambda(cfg: TrainConfig):
    def f(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))

    return f


def build_optimizer(model: torch.nn.Module, cfg: TrainConfig):
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 else decay).append(p)  # no weight decay on biases and norms
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    try:  # one fused kernel over all parameters (torch >= 2.4 on CPU and CUDA): 8x faster than the loop on a CPU
        opt = torch.optim.AdamW(groups, lr=cfg.lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        opt = torch.optim.AdamW(groups, lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    return opt, sched


def _autocast(device: torch.device, enabled: bool):
    if device.type == "cuda" and enabled:
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return torch.autocast("cpu", enabled=False)


def reached_parameters(model: torch.nn.Module, batch, loss_fn) -> Set[int]:
    """ids of the parameters the autograd graph of ``loss_fn(model(batch))`` reaches, found by walking the
    graph (no backward pass). The model's buffers (batch-norm statistics) and the torch random state are
    put back afterwards, so a run that probes is the run that does not."""
    buffers = {name: b.detach().clone() for name, b in model.named_buffers()}
    cpu_rng = torch.get_rng_state()
    cuda_rng = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    try:
        loss = loss_fn(model(batch))
        reached: Set[int] = set()
        seen, stack = set(), [loss.grad_fn]
        while stack:
            fn = stack.pop()
            if fn is None or fn in seen:
                continue
            seen.add(fn)
            variable = getattr(fn, "variable", None)  # an AccumulateGrad node: a leaf
            if variable is not None:
                reached.add(id(variable))
            stack.extend(f for f, _ in fn.next_functions)
        del loss
    finally:
        with torch.no_grad():
            for name, b in model.named_buffers():
                b.copy_(buffers[name])
        torch.set_rng_state(cpu_rng)
        if cuda_rng is not None:
            torch.cuda.set_rng_state_all(cuda_rng)
    return reached


def unused_parameters(model: torch.nn.Module, batch, loss_fn) -> List[str]:
    """Names of the trainable parameters a training step leaves without a gradient (e.g. ResNet stages
    above the last level the image branch reads)."""
    reached = reached_parameters(model, batch, loss_fn)
    return [n for n, p in model.named_parameters() if p.requires_grad and id(p) not in reached]


def train(
    model_cfg: TACOccConfig,
    train_cfg: TrainConfig,
    cache_dir: Path,
    run_dir: Path,
    resume: bool = False,
    device: Optional[torch.device] = None,
    show_progress: bool = True,
    stop_after: Optional[int] = None,
    report: Optional[bool] = None,
    build_model=TACOcc,
) -> List[Dict[str, float]]:
    """Train; returns the logged rows of this call. ``stop_after`` ends the call early at that step
    (as an interruption would), leaving a checkpoint, so tests can resume. ``report``: print where the
    time went at the end (default: when ``show_progress``)."""
    from tqdm import tqdm

    dist = init_distributed()
    if device is None:
        device = (
            torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
            if torch.cuda.is_available()
            else torch.device("cpu")
        )
    if device.type == "cuda":
        if device.index is None:  # torch.cuda.set_device needs an index
            device = torch.device("cuda", torch.cuda.current_device())
        torch.cuda.set_device(device)
    run_dir = Path(run_dir)
    manifest = check_cache(cache_dir, model_cfg, train_cfg.cached_voxels)
    dataset = CacheDataset(
        cache_dir, split=train_cfg.split, columns=training_columns(model_cfg, train_cfg.cached_voxels)
    )
    start_step = 0
    payload = None
    if resume:
        last = latest_checkpoint(run_dir)
        if last is None:
            raise DataError(run_dir / "checkpoints", "--resume: no checkpoint to resume from")
        payload = load_checkpoint(last)
        if payload["model_config"] != json.loads(json.dumps(model_cfg.to_dict())):
            raise DataError(last, "--resume: the checkpoint was written for a different model config")
        start_step = int(payload["step"])
    elif (run_dir / "checkpoints").is_dir() and latest_checkpoint(run_dir) is not None:
        raise DataError(run_dir, "holds checkpoints already: pass --resume to continue, or choose a new --out")

    if train_cfg.threads > 0:
        torch.set_num_threads(train_cfg.threads)
    torch.manual_seed(train_cfg.seed)
    model = build_model(model_cfg).to(device)
    opt, sched = build_optimizer(model, train_cfg)
    if payload is not None:
        model.load_state_dict(payload["model"])
        opt.load_state_dict(payload["optimizer"])
        sched.load_state_dict(payload["scheduler"])
        class_weights = payload["class_weights"]
    else:
        class_weights = (
            class_weights_from_label_counts(split_class_counts(dataset, model_cfg.head.num_classes))
            if model_cfg.loss.class_weights
            else None
        )
        if dist.main:
            run_dir.mkdir(parents=True, exist_ok=True)
            write_text_atomic(
                run_dir / "config.json",
                json.dumps(
                    {
                        "model": model_cfg.to_dict(),
                        "train": train_cfg.to_dict(),
                        "cache": str(Path(cache_dir).resolve()),
                        "cache_counts": manifest["counts"],
                    },
                    indent=1,
                    sort_keys=True,
                ),
            )
    cw = None if class_weights is None else class_weights.to(device)
    depth_bins = model_cfg.image.depth_bins().to(device)

    def loss_terms(out, batch):
        return training_loss(out, batch, model_cfg.loss, cw, depth_bins, tuple(model_cfg.image.image_size))

    net = model
    if dist.world_size > 1:
        # DDP's search for unused parameters walks the graph every step; pay for it only when a step
        # really leaves parameters out (every rank probes the same sample, so all agree)
        model.train()
        probe = collate([dataset[0]]).to(device)
        with _autocast(device, train_cfg.amp):
            unused = unused_parameters(model, probe, lambda out: loss_terms(out, probe)["total"])
        if unused and dist.main:
            print(
                f"tacocc-train: {len(unused)} parameters get no gradient (e.g. {unused[0]}): "
                "DistributedDataParallel searches for unused parameters every step"
            )
        ids = [device.index] if device.type == "cuda" else None
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids, find_unused_parameters=bool(unused))

    stop = train_cfg.steps if stop_after is None else min(train_cfg.steps, stop_after)
    sampler = StepBatchSampler(
        len(dataset), train_cfg.seed, start_step, stop, train_cfg.batch_size, dist.rank, dist.world_size
    )
    loader = torch.utils.data.DataLoader(
        dataset, batch_sampler=sampler, collate_fn=collate, num_workers=train_cfg.workers, persistent_workers=False
    )
    log_path = run_dir / "log.csv"
    board = (
        open_tensorboard(train_cfg.tensorboard, run_dir, model_cfg.labelset, purge_step=start_step + 1)
        if dist.main
        else None
    )
    rows: List[Dict[str, float]] = []
    bar = tqdm(
        total=stop - start_step,
        initial=0,
        desc="train",
        unit="step",
        disable=not (show_progress and dist.main),
        dynamic_ncols=True,
    )
    model.train()
    timer = StepTimer(model, device)
    t_last, n_last = time.perf_counter(), 0

    def checkpoint(step: int) -> None:
        if dist.main:
            save_checkpoint(
                run_dir,
                step,
                {
                    "model": model.state_dict(),
                    "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(),
                    "rng": rng_state(),
                    "model_config": json.loads(json.dumps(model_cfg.to_dict())),
                    "train_config": train_cfg.to_dict(),
                    "class_weights": class_weights,
                },
            )

    batches = iter(loader)  # creating the iterator draws from the torch RNG: restore the state after it
    if payload is not None:
        set_rng_state(payload["rng"])
    step = start_step
    while step < stop:
        with timer.phase("data"):
            batch = next(batches).to(device)
        picture = board is not None and (step + 1) % train_cfg.image_every == 0
        if picture and model.rendering is not None:
            model.rendering.keep_next_images = True
        with _autocast(device, train_cfg.amp):
            with timer.phase("forward"):
                out = net(batch)
            with timer.phase("loss"):
                terms = loss_terms(out, batch)
        loss = terms["total"]
        if not torch.isfinite(loss):
            bar.close()
            timer.remove()
            raise TrainingDiverged(
                f"loss is {loss.item()} at step {step}; the last good checkpoint is kept "
                f"({latest_checkpoint(run_dir) or 'none written yet'})"
            )
        with timer.phase("backward"):
            opt.zero_grad(set_to_none=True)
            loss.backward()
        with timer.phase("optimizer"):
            torch.nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip)
            opt.step()
            sched.step()
        step += 1
        timer.steps += 1
        n_last += batch.size * dist.world_size
        bar.update(1)
        with timer.phase("logging"):
            if step % train_cfg.log_every == 0 or step == stop:
                now = time.perf_counter()
                row = {
                    "step": step,
                    "loss": float(loss.detach()),
                    "lr": sched.get_last_lr()[0],
                    "samples_per_s": n_last / max(now - t_last, 1e-9),
                }
                row.update({k: float(v.detach()) for k, v in terms.items() if k in LOG_FIELDS and k != "total"})
                t_last, n_last = now, 0
                rows.append(row)
                bar.set_postfix(loss=f"{row['loss']:.3f}", sps=f"{row['samples_per_s']:.2f}")
                if dist.main:
                    _append_csv(log_path, row)
                if board is not None:
                    board.scalars(step, {"total" if k == "loss" else k: v for k, v in row.items()})
                    board.chosen_k(step, out.chosen_k(0))
            if picture:
                board.prediction(step, batch.labels, out.head.coarse_logits)
                if model.rendering is not None:
                    board.rendering(step, model.rendering.last_result)
            if step % train_cfg.checkpoint_every == 0 or step == stop:
                checkpoint(step)
    bar.close()
    timer.remove()
    if board is not None:
        board.close()
    if dist.main and timer.steps:
        write_text_atomic(run_dir / "timing.json", json.dumps(timer.as_dict(), indent=1))
        if show_progress if report is None else report:
            print(f"tacocc-train: where the time went: {timer.report()}")
    if dist.main and step == train_cfg.steps:
        try:
            from .curves import save_training_curve

            save_training_curve(log_path, run_dir / "training_curve.png")
        except Exception as exc:  # a picture must never fail a finished run
            print(f"tacocc-train: could not draw the training curve ({exc})")
    return rows


def _append_csv(path: Path, row: Dict[str, float]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)
