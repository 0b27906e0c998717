"""Benchmark: what Occ3D-nuScenes labels cost, side by side with the same work without them.

- synth: `tacocc-prep synth` with and without ``--occ3d`` (semantics on Occ3D's grid, the lidar mask
  traced through the keyframe's and its sweeps' rays, the camera mask), one worker, and where the extra
  time goes;
- prep: `tacocc-prep nuscenes --occ3d-root` against ``--occ-root`` on the same world (one worker; the
  faster of two runs each, alternating, the devkit's table loading included).

    python benchmarks/bench_occ3d.py [--scenes 2 --frames 4 --sweeps 9 --image-size 400x225]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from tacocc_prep.cli import main as prep_main  # noqa: E402
from tacocc_prep.synth.config import SynthConfig  # noqa: E402
from tacocc_prep.synth.nuscenes.write import generate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--sweeps", type=int, default=9)
    ap.add_argument("--image-size", default="400x225")
    args = ap.parse_args()
    w, h = (int(v) for v in args.image_size.split("x"))
    keyframes = args.scenes * args.frames
    tmp = Path(tempfile.mkdtemp(prefix="bench_occ3d_"))
    try:
        synth = {}
        for occ3d in (False, True):
            cfg = SynthConfig(
                scenes=args.scenes,
                frames=args.frames,
                sweeps=args.sweeps,
                image_width=w,
                image_height=h,
                workers=1,
                occ3d=occ3d,
            )
            t0 = time.perf_counter()
            summary = generate(cfg, tmp / f"synth_{occ3d}", show_progress=False)
            synth[occ3d] = (time.perf_counter() - t0, summary["seconds_by_stage"])
        world = tmp / "synth_True"
        # prep alternates the two label sources, twice, and keeps each one's faster run: the first run in a
        # process also pays for importing the devkit and loading numba's compiled loops
        prep = {}
        for rep in range(2):
            for name, labels in (
                ("--occ-root", ["--occ-root", str(world / "occupancy")]),
                ("--occ3d-root", ["--occ3d-root", str(world / "occ3d")]),
            ):
                out = tmp / f"{name.strip('-')}_{rep}"
                t0 = time.perf_counter()
                assert (
                    prep_main(
                        ["nuscenes", "--dataroot", str(world / "nuscenes"), *labels, "--out", str(out), "--quiet"]
                    )
                    == 0
                )
                prep[name] = min(prep.get(name, float("inf")), time.perf_counter() - t0)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(
        f"\n{args.scenes} scenes x {args.frames} keyframes, {args.sweeps} sweeps per keyframe, 6 cameras at "
        f"{args.image_size}, one worker, {os.cpu_count()} cpus"
    )
    print(f"{'step':<34} {'wall s':>8} {'ms / keyframe':>14}")
    for occ3d, label in ((False, "synth (baseline)"), (True, "synth --occ3d")):
        wall = synth[occ3d][0]
        print(f"{label:<34} {wall:>8.1f} {1000 * wall / keyframes:>14.0f}")
    for name, wall in prep.items():
        print(
            f"{'prep nuscenes ' + name + (' (baseline)' if name == '--occ-root' else ''):<34} {wall:>8.1f} "
            f"{1000 * wall / keyframes:>14.0f}"
        )
    extra = synth[True][1].get("occ3d labels", 0.0)
    print(
        f"\nsynth --occ3d: its 'occ3d labels' stage took {extra:.1f} s ({1000 * extra / keyframes:.0f} ms per keyframe); "
        f"the other stages, {sum(v for k, v in synth[True][1].items() if k != 'occ3d labels'):.1f} s, as without it "
        f"({sum(synth[False][1].values()):.1f} s)"
    )


if __name__ == "__main__":
    main()
