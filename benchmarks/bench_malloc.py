"""Benchmark: what ``tacocc_prep.malloc.reuse_freed_memory`` saves on prep's lidar stages.

Denoising and voxelizing aggregated sweeps (about 300,000 points per keyframe) allocate and free
megabyte-sized numpy temporaries thousands of times per keyframe. With glibc's default settings each
one is a fresh ``mmap`` whose pages fault in again. This runs the two stages on the same keyframes in
fresh processes, with glibc's defaults and with the setting prep's workers use, interleaved
``--repeat`` times: alone, and as two processes side by side (how ``--workers 2`` runs on 2 cores).
It prints the fastest run of each, with its system time and page faults.

    python benchmarks/bench_malloc.py [--data DIR] [--keyframes 8] [--repeat 3]
    # DIR: a `tacocc-prep synth` output; default: generate a small one (400x225 cameras: only the lidar
    # is used here)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

_CHILD = r"""
import json, os, resource, sys, time
os.environ["OPENBLAS_NUM_THREADS"] = "1"
tuned = sys.argv[1] == "1"
if tuned:
    from tacocc_prep.malloc import reuse_freed_memory
    assert reuse_freed_memory()
from pathlib import Path
from tacocc_prep.lidar import aggregate_refs, denoise, voxelize
from tacocc_prep.nuscenes_reader import build_tasks, open_nuscenes, read_splits
from tacocc_prep.prep_config import tiny

data, count = Path(sys.argv[2]), int(sys.argv[3])
cfg, grid = tiny().lidar, tiny().voxel_grid
nusc = open_nuscenes(data / "nuscenes", "v1.0-trainval")
tasks = build_tasks(nusc, read_splits(data / "nuscenes", "v1.0-trainval"), None, data / "occupancy", cfg.nsweeps)[:count]
clouds = [aggregate_refs(t.sweeps, t.token, cfg) for t in tasks]
voxelize(clouds[0].points[denoise(clouds[0], cfg).keep], grid)  # warm-up
r0 = resource.getrusage(resource.RUSAGE_SELF)
t0 = time.perf_counter()
for cloud in clouds:
    voxelize(cloud.points[denoise(cloud, cfg).keep], grid)
seconds = time.perf_counter() - t0
r1 = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"ms": 1000 * seconds / len(clouds), "sys_ms": 1000 * (r1.ru_stime - r0.ru_stime) / len(clouds),
                  "faults": (r1.ru_minflt - r0.ru_minflt) / len(clouds)}))
"""


def run(tuned: bool, data: Path, keyframes: int, side_by_side: int) -> dict:
    """``side_by_side`` fresh processes at once; the slowest one's figures."""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _CHILD, "1" if tuned else "0", str(data), str(keyframes)],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        for _ in range(side_by_side)
    ]
    results = []
    for p in procs:
        out, _ = p.communicate()
        if p.returncode:
            raise SystemExit(f"child failed with exit code {p.returncode}")
        results.append(json.loads(out.strip().splitlines()[-1]))
    return max(results, key=lambda r: r["ms"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--keyframes", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=3, help="runs of every row, interleaved; the fastest counts")
    args = ap.parse_args()
    data = args.data
    if data is None:
        from tacocc_prep.synth.config import SynthConfig
        from tacocc_prep.synth.nuscenes.write import generate

        data = Path(tempfile.mkdtemp(prefix="bench_malloc_")) / "synth"
        generate(SynthConfig(scenes=1, frames=args.keyframes, sweeps=9, workers=2), data, show_progress=False)
    rows = [
        ("1 process, glibc's defaults", False, 1),
        ("1 process, reuse_freed_memory", True, 1),
        ("2 processes side by side, glibc's defaults", False, 2),
        ("2 processes side by side, reuse_freed_memory", True, 2),
    ]
    best: dict = {}
    for _ in range(args.repeat):
        for name, tuned, n in rows:
            r = run(tuned, data, args.keyframes, n)
            if name not in best or r["ms"] < best[name]["ms"]:
                best[name] = r
    print(
        f"\ndenoise + voxelize, {args.keyframes} keyframes, fastest of {args.repeat} runs "
        f"(side by side: the slower process)"
    )
    print(f"{'':<48}{'ms/keyframe':>12}{'of it system':>14}{'page faults':>13}")
    for name, _, _ in rows:
        r = best[name]
        print(f"{name:<48}{r['ms']:>12.1f}{r['sys_ms']:>14.1f}{r['faults']:>13.0f}")


if __name__ == "__main__":
    main()
