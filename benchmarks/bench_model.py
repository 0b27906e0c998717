"""Benchmark: one training step of a preset on CPU (or CUDA), per module, forward and backward, beside a
baseline checkout of the library measured in the same run.

    python benchmarks/bench_model.py --cache CACHE [--config tiny] [--baseline main] [--threads 1 2]
                                     [--repeats 5] [--rounds 1] [--sample 0] [--checkpoint CKPT]
                                     [--baseline-cache CACHE]

Each (checkout, thread count) runs in a fresh process on the same cache sample: the model is built from
seed 0, two warm-up steps, then ``--repeats`` staged steps (`step_profile.staged_step`: the graph cut at
every module, each module's forward and backward timed on its own) and ``--repeats`` ordinary steps
(forward, loss, backward, AdamW, timed whole). Figures are the best of the repeats (other jobs on a shared
machine only ever add to a run), each stage's on its own. ``--baseline REF`` checks the git ref
out into a temporary worktree (removed afterwards) and runs the same measuring code against it
(``PYTHONPATH``), so "before" and "after" share the machine, the load and the sample; ``--baseline-dir``
takes an existing checkout instead. Without ``--cache`` a synthetic batch of the same shapes is used
(random labels: every voxel occupied, the worst case for the head).

With a cache, each checkout reads it as its training does (only the columns its training reads, where
the checkout says which: `tacocc.train.columns`), and the data loader's cost is measured too: every
training sample read, decoded and collated once, in a fixed shuffled order from a fresh dataset (no
row group held over), ms per sample, best of ``--repeats`` passes. A baseline that reads another cache
format takes ``--baseline-cache`` (a cache its own prep built from the same data; `bench_prep.py
--keep-caches DIR` builds both).

The untrained model is the expensive case for a cascade head that refines wherever it predicts
"occupied"; ``--checkpoint`` measures the same step from a trained run's weights instead.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
COLUMNS = ("image", "lidar", "fuser", "rendering", "head", "loss", "optimizer")


def synthetic_batch(cfg):
    import torch

    from tacocc.model.batch import Batch

    g = torch.Generator().manual_seed(0)
    H, W = cfg.image.image_size
    K = torch.tensor([[W / 2, 0, W / 2, 0], [0, W / 2, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    mats = []
    for yaw in torch.arange(6) * (torch.pi / 3):
        c, s = torch.cos(yaw), torch.sin(yaw)
        # lidar (x right, y forward, z up) -> camera (x right, y down, z forward), turned by yaw
        R = torch.tensor([[c, -s, 0], [0, 0, -1], [s, c, 0]], dtype=torch.float32)
        T = torch.eye(4)
        T[:3, :3] = R
        mats.append(K @ T)
    pts = torch.rand(150_000, 5, generator=g) * torch.tensor([100, 100, 6, 255, 0.5]) - torch.tensor([50, 50, 4, 0, 0])
    labels = torch.randint(0, 17, (1, *cfg.head.label_shape), generator=g)
    return Batch(torch.rand(1, 6, 3, H, W, generator=g), torch.stack(mats)[None], [pts], labels)


def loader_ms(cache: str, columns, repeats: int) -> float:
    """ms per sample to read, decode and collate every training sample of ``cache`` (best of ``repeats``)."""
    import time

    import torch

    from tacocc.cache.dataset import CacheDataset
    from tacocc.model.batch import collate

    n = len(CacheDataset(cache, split="train", columns=columns))
    order = torch.randperm(n, generator=torch.Generator().manual_seed(0)).tolist()
    best = float("inf")
    for _ in range(repeats):
        ds = CacheDataset(cache, split="train", columns=columns)  # fresh: no row group held over
        t0 = time.perf_counter()
        for i in order:
            collate([ds[i]])
        best = min(best, (time.perf_counter() - t0) / n)
    return 1e3 * best


def worker(args) -> dict:
    """Runs in the measured checkout's process: prints one JSON line of medians."""
    import torch
    from step_profile import staged_step, whole_step

    import tacocc
    from tacocc.model.batch import collate
    from tacocc.model.config import config_by_name
    from tacocc.model.objective import training_loss
    from tacocc.model.tacocc import TACOcc, count_parameters

    torch.set_num_threads(args.threads)
    cfg = config_by_name(args.config)
    torch.manual_seed(0)
    model = TACOcc(cfg)
    if args.checkpoint:
        model.load_state_dict(torch.load(args.checkpoint, map_location="cpu", weights_only=False)["model"])
    device = torch.device(args.device)
    model.to(device).train()
    loader = None
    if args.cache:
        from tacocc.cache.dataset import DEFAULT_COLUMNS, CacheDataset

        try:  # the columns this checkout's training reads
            from tacocc.train.columns import training_columns

            columns = training_columns(cfg)
        except ImportError:  # a checkout from before tacocc.train.columns: training read every column
            columns = DEFAULT_COLUMNS
        batch = collate([CacheDataset(args.cache, split="train", columns=columns)[args.sample]])
        loader = loader_ms(args.cache, columns, args.repeats)
    else:
        batch = synthetic_batch(cfg)
    batch = batch.to(device)
    from tacocc.train.config import TrainConfig
    from tacocc.train.loop import build_optimizer

    opt, _ = build_optimizer(model, TrainConfig())  # what tacocc-train builds

    def loss_fn(out):
        return training_loss(out, batch, cfg.loss)["total"]

    for _ in range(2):
        whole_step(model, batch, loss_fn, opt)
    staged = [staged_step(model, batch, loss_fn, opt) for _ in range(args.repeats)]
    whole = [whole_step(model, batch, loss_fn, opt) for _ in range(args.repeats)]
    best = {k: [min(s[k][i] for s in staged) for i in (0, 1)] for k in staged[0]}
    return {
        "module_file": tacocc.__file__,
        "params": count_parameters(model),
        "staged": best,
        "staged_total": min(sum(f + b for f, b in s.values()) for s in staged),
        "step": min(whole),
        "step_median": statistics.median(whole),
        "loader_ms": loader,
    }


def run_checkout(src: Path, args, threads: int, cache=None) -> dict:
    cmd = [
        sys.executable,
        str(HERE / "bench_model.py"),
        "--worker",
        "--threads",
        str(threads),
        "--config",
        args.config,
        "--repeats",
        str(args.repeats),
        "--sample",
        str(args.sample),
        "--device",
        args.device,
    ]
    if cache or args.cache:
        cmd += ["--cache", str(cache or args.cache)]
    if args.checkpoint:
        cmd += ["--checkpoint", str(args.checkpoint)]
    env = dict(os.environ, PYTHONPATH=str(src) + os.pathsep + str(HERE))
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"bench_model: the run against {src} failed:\n{res.stderr[-3000:]}")
    out = json.loads(res.stdout.strip().splitlines()[-1])
    if not Path(out["module_file"]).resolve().is_relative_to(Path(src).resolve()):
        raise SystemExit(f"bench_model: {src} was asked for but {out['module_file']} was imported")
    return out


def _best(a: dict, b: dict) -> dict:
    """The per-stage and per-step minimum of two measurements of one checkout."""
    if a is None:
        return b
    staged = {k: [min(a["staged"][k][i], b["staged"][k][i]) for i in (0, 1)] for k in a["staged"]}
    return dict(
        a,
        staged=staged,
        staged_total=min(a["staged_total"], b["staged_total"]),
        step=min(a["step"], b["step"]),
        step_median=min(a["step_median"], b["step_median"]),
        loader_ms=None if a.get("loader_ms") is None else min(a["loader_ms"], b["loader_ms"]),
    )


def _row(name: str, threads: int, r: dict) -> str:
    cells = []
    for c in COLUMNS:
        f, b = r["staged"].get(c, (0.0, 0.0))
        cells.append(f"{f:5.2f} / {b:5.2f}" if c != "optimizer" else f"{f:5.2f}")
    return (
        f"| {name} | {threads} | " + " | ".join(cells) + f" | {r['staged_total']:.2f} | **{r['step']:.2f}** "
        f"({r.get('step_median', r['step']):.2f}) |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--cache", default=None, help="a tacocc cache; its first training sample (or --sample) is the batch"
    )
    ap.add_argument("--sample", type=int, default=0, help="row of the cache's training split")
    ap.add_argument("--config", default="tiny", help="model preset (tiny, tiny/l_pc, ...)")
    ap.add_argument(
        "--baseline", default=None, metavar="REF", help="a git ref to measure beside this checkout (e.g. main)"
    )
    ap.add_argument("--baseline-dir", type=Path, default=None, help="an existing checkout to measure beside this one")
    ap.add_argument(
        "--baseline-cache", default=None, help="the cache the baseline reads (its own prep's; default: --cache)"
    )
    ap.add_argument("--checkpoint", default=None, help="start from a trained run's checkpoint instead of seed 0")
    ap.add_argument("--repeats", type=int, default=5, help="steps timed per process")
    ap.add_argument("--rounds", type=int, default=1, help="processes per checkout and thread count, alternating")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        args.threads = args.threads[0]
        print(json.dumps(worker(args)))
        return

    checkouts = []
    caches = {}
    tmp = None
    if args.baseline_dir is not None:
        checkouts.append((f"baseline ({args.baseline_dir})", args.baseline_dir))
    elif args.baseline is not None:
        tmp = Path(tempfile.mkdtemp(prefix="tacocc-baseline-")) / "tree"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(tmp), args.baseline], check=True
        )
        rev = subprocess.run(
            ["git", "-C", str(tmp), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        checkouts.append((f"{args.baseline} ({rev})", tmp))
    if checkouts and args.baseline_cache:
        caches[checkouts[0][0]] = args.baseline_cache
    rev = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
    ).stdout.strip()
    checkouts.append((f"this checkout ({rev}{'+changes' if dirty else ''})", ROOT))
    try:
        results = {}
        for threads in args.threads:
            # rounds alternate the checkouts, and each figure is its best over the rounds: a burst of
            # other jobs on a shared machine then spoils a round of one checkout, not the comparison
            for round_ in range(args.rounds):
                for name, src in checkouts:
                    r = run_checkout(src, args, threads, caches.get(name))
                    print(
                        f"measured {name}, {threads} thread(s), round {round_ + 1}: step {r['step']:.2f} s", flush=True
                    )
                    results[(name, threads)] = _best(results.get((name, threads)), r)
    finally:
        if tmp is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp)], check=False)
    source = f"cache {args.cache}, sample {args.sample}" if args.cache else "synthetic batch"
    if args.baseline_cache:
        source += f" (the baseline: {args.baseline_cache})"
    weights = f"weights of {args.checkpoint}" if args.checkpoint else "untrained (seed 0)"
    print(
        f"\n{args.config}, {source}, batch 1, {weights}, {args.device}, {os.cpu_count()} cpus; "
        f"seconds per stage, forward / backward, best of {args.repeats} steps x {args.rounds} round(s)"
    )
    print("| checkout | threads | " + " | ".join(COLUMNS) + " | staged sum | training step (median) |")
    print("|---" * (len(COLUMNS) + 4) + "|")
    for threads in args.threads:
        for name, _ in checkouts:
            print(_row(name, threads, results[(name, threads)]))
    if args.cache:
        print(f"\nper training sample: the data loader (ms, best of {args.repeats} passes) and the training step (s)")
        print("| checkout | threads | loader ms per sample | training step s (median) |")
        print("|---|---|---|---|")
        for threads in args.threads:
            for name, _ in checkouts:
                r = results[(name, threads)]
                print(f"| {name} | {threads} | {r['loader_ms']:.1f} | {r['step']:.3f} ({r['step_median']:.3f}) |")
    if len(checkouts) == 2:
        for threads in args.threads:
            base, new = (results[(name, threads)] for name, _ in checkouts)
            per = ", ".join(
                f"{c} {sum(base['staged'][c]) / max(sum(new['staged'][c]), 1e-9):.1f}x"
                for c in COLUMNS
                if sum(base["staged"].get(c, (0, 0))) > 0.005
            )
            print(
                f"\n{threads} thread(s): training step {base['step']:.2f} s -> {new['step']:.2f} s, "
                f"{base['step'] / new['step']:.1f}x faster ({per})"
            )


if __name__ == "__main__":
    main()
