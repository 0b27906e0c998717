"""Benchmark: generating the synthetic world (issue target: 4 scenes x 20 frames at 400x225 with
10-sweep lidar in under 2 minutes on 2 cores). Prints wall time for 1 and 2 workers and where the time goes.

    python benchmarks/bench_synth.py [--scenes 4 --frames 20 --sweeps 9 --image-size 400x225]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from tacocc_prep.synth.config import SynthConfig  # noqa: E402
from tacocc_prep.synth.nuscenes.write import generate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--sweeps", type=int, default=9)
    ap.add_argument("--image-size", default="400x225")
    ap.add_argument("--workers", type=int, nargs="+", default=[2, 1])
    args = ap.parse_args()
    w, h = (int(v) for v in args.image_size.split("x"))
    rows = []
    for workers in args.workers:
        cfg = SynthConfig(
            scenes=args.scenes, frames=args.frames, sweeps=args.sweeps, image_width=w, image_height=h, workers=workers
        )
        out = Path(tempfile.mkdtemp(prefix="bench_synth_"))
        t0 = time.perf_counter()
        summary = generate(cfg, out / "data", show_progress=False)
        wall = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in (out / "data").rglob("*") if p.is_file()) / 1e6
        rows.append((workers, wall, size, summary["seconds_by_stage"]))
        shutil.rmtree(out)
    print(
        f"\nsynth: {args.scenes} scenes x {args.frames} keyframes, {args.sweeps} sweeps/keyframe, 6 cameras at {args.image_size}, {os.cpu_count()} cpus"
    )
    print(f"{'workers':>8} {'wall s':>8} {'MB':>8}   keyframes/s")
    for workers, wall, size, _ in rows:
        print(f"{workers:>8} {wall:>8.1f} {size:>8.0f}   {args.scenes * args.frames / wall:.2f}")
    print("\nwhere the time goes (cpu-seconds summed over workers):")
    for workers, wall, _, stages in rows:
        total = sum(stages.values())
        parts = ", ".join(
            f"{k} {v:.1f} s ({100 * v / total:.0f}%)" for k, v in sorted(stages.items(), key=lambda kv: -kv[1])
        )
        print(f"  {workers} worker(s): {parts}")


if __name__ == "__main__":
    main()
