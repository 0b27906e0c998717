"""Check: a `tiny` training run on the cache's voxels gives the losses of the same run on the dynamic voxels
of the cache's points, step by step, to the last bit.

    python benchmarks/same_losses.py --cache CACHE [--steps 100] [--config tiny] [--threads 1] [--split train]

Two runs of ``--steps`` steps from seed 0 in this process, one after the other, logging every step:
``cached_voxels=true`` (the loader reads the voxel columns, not the points; the lidar branch takes the
voxels) and ``cached_voxels=false`` (the loader reads the points; the lidar branch voxelizes them with
`tacocc.ops.voxelize.dynamic_voxelize`). Prints both loss columns and the first step where they differ;
exits 1 on any difference. Prep computes the cached features as ``dynamic_voxelize`` does (the same float64
sums in the same order, rounded once), so the two runs' inputs, and with one thread every operation after
them, are the same.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, required=True, help="a tacocc cache built for the preset")
    ap.add_argument("--config", default="tiny", help="model preset")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--split", default="train")
    args = ap.parse_args(argv)

    from tacocc.model.config import config_by_name
    from tacocc.presets import train_config
    from tacocc.train.loop import train

    cfg = config_by_name(args.config)
    base = replace(
        train_config(args.config.partition("/")[0]),
        steps=args.steps,
        log_every=1,
        checkpoint_every=args.steps,
        threads=args.threads,
        tensorboard="off",
        split=args.split,
    )
    runs, seconds = {}, {}
    with tempfile.TemporaryDirectory(prefix="tacocc-same-losses-") as tmp:
        for cached in (True, False):
            t0 = time.perf_counter()
            rows = train(
                cfg,
                replace(base, cached_voxels=cached),
                args.cache,
                Path(tmp) / f"run-{cached}",
                show_progress=False,
                report=False,
            )
            seconds[cached] = time.perf_counter() - t0
            runs[cached] = [r["loss"] for r in rows]
    a, b = runs[True], runs[False]
    first = next((i + 1 for i, (x, y) in enumerate(zip(a, b)) if x != y), None)
    print(
        f"\n{args.config}, {args.steps} steps from seed 0 on {args.cache} ({args.split}), {args.threads} thread(s): "
        f"training loss per step"
    )
    print("| step | cached voxels | dynamic voxels of the points | same bits |")
    print("|---|---|---|---|")
    for i, (x, y) in enumerate(zip(a, b)):
        print(f"| {i + 1} | {x!r} | {y!r} | {'yes' if x == y else 'NO'} |")
    print(
        f"\nrun time: {seconds[True]:.0f} s on cached voxels, {seconds[False]:.0f} s on the points, one after the "
        "other (not a speed comparison: bench_model.py measures that, side by side)"
    )
    same = first is None and len(a) == len(b) == args.steps
    print(f"all {args.steps} losses identical, bit for bit" if same else f"DIFFERENT: first at step {first or len(a)}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
