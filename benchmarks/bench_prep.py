"""Benchmark: `tacocc-prep nuscenes` keyframes/s against the floor of only reading the same inputs
(the keyframe's and its sweeps' .pcd.bin files, and decoding its six JPEGs), in the same run.
Issue target: within 2x of the floor on 2 cores.

The baseline rows run the same prep with the lidar loops in numpy (``TACOCC_NUMBA=0``: the previous
implementation; the same decisions, so the same cache bytes, which is checked), interleaved with ours.

    python benchmarks/bench_prep.py [--data DIR] [--image-size 1600x900] [--workers 1 2] [--no-baseline]
                                    [--repeat 3] [--preset tiny] [--long-copies 4]
    # DIR: a `tacocc-prep synth` output; default: generate one with nuScenes-sized cameras (1600x900:
    # the floor then decodes what a real keyframe's floor decodes; at 400x225 it is 16x smaller)

The floor is measured in one process and in two (the JPEGs and files split between them), so that the
2-worker prep row has a 2-core floor to compare with. Every process here keeps freed memory for reuse
(``pipelines/malloc.py``), as prep's workers do (``benchmarks/bench_malloc.py`` measures what that
saves). Each row runs ``--repeat`` times, interleaved, and its fastest run counts. The "at scale" rows
leave the pool's start-up out (2-3 s: spawning, imports, numba's cache, OpenCV's colour tables), which a
real dataset spreads over hours: the keyframes a run over ``--long-copies`` copies of them adds over the
plain run, per second added.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import tempfile
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402


@contextlib.contextmanager
def numpy_loops(on: bool):
    """The lidar stages' numpy twins instead of the numba loops, here and in spawned workers."""
    from pipelines import lidar_kernels

    before, env = lidar_kernels.AVAILABLE, os.environ.get("TACOCC_NUMBA")
    if on:
        lidar_kernels.AVAILABLE = False
        os.environ["TACOCC_NUMBA"] = "0"
    try:
        yield
    finally:
        lidar_kernels.AVAILABLE = before
        if env is None:
            os.environ.pop("TACOCC_NUMBA", None)
        else:
            os.environ["TACOCC_NUMBA"] = env


def floor_pass(tasks) -> float:
    from pipelines.lidar import read_pcd_bin

    t0 = time.perf_counter()
    for t in tasks:
        for s in t.sweeps:
            read_pcd_bin(s.path)
        for c in t.cameras:
            cv2.imread(c.path, cv2.IMREAD_COLOR)
    return time.perf_counter() - t0


def _floor_part(paths) -> None:
    from pipelines.lidar import read_pcd_bin

    for kind, path in paths:
        read_pcd_bin(path) if kind == "lidar" else cv2.imread(path, cv2.IMREAD_COLOR)


def _floor_ready(barrier) -> None:
    from pipelines.malloc import reuse_freed_memory

    reuse_freed_memory()  # as prep's workers
    _floor_part([])  # imports done
    barrier.wait()


def floor_pass_2(tasks) -> float:
    """The same reads and decodes split over two processes. The clock starts once both workers have
    started and imported what they use (``Pool()`` returns before that: timing from there would count
    their start-up as reading)."""
    import multiprocessing as mp

    paths = [("lidar", s.path) for t in tasks for s in t.sweeps] + [("jpeg", c.path) for t in tasks for c in t.cameras]
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(3)
    with ctx.Pool(2, initializer=_floor_ready, initargs=(barrier,)) as pool:
        barrier.wait()
        t0 = time.perf_counter()
        pool.map(_floor_part, [paths[0::2], paths[1::2]], chunksize=1)
        return time.perf_counter() - t0


def stage_pass(tasks, cfg) -> dict:
    """Seconds per stage of `process_sample`, run stage by stage on one core."""
    from pipelines.cameras import ImageGeometry, camera_matrices, decode_factor, read_image, resize_image
    from pipelines.lidar import aggregate_refs, denoise, voxelize
    from pipelines.sky import sky_mask
    from tacocc.cache.codec import encode_jpeg
    from tacocc.grid import GridSpec
    from tacocc.occupancy import load_occupancy
    from tacocc.targets import target_counts

    sec = defaultdict(float)
    grid = GridSpec(tuple(cfg.label_range), tuple(cfg.label_voxel))
    for t in tasks:
        t0 = time.perf_counter()
        agg = aggregate_refs(t.sweeps, t.token, cfg.lidar)
        t1 = time.perf_counter()
        keep = denoise(agg, cfg.lidar).keep
        t2 = time.perf_counter()
        voxelize(agg.points[keep], cfg.lidar)
        t3 = time.perf_counter()
        sec["lidar: read + aggregate"] += t1 - t0
        sec[f"lidar: denoise ({cfg.lidar.outlier_search})"] += t2 - t1
        sec["lidar: voxelize"] += t3 - t2
        for c in t.cameras:
            a = time.perf_counter()
            r = decode_factor(c.width, c.height, cfg.image_width, cfg.image_height)
            rgb = read_image(c.path, t.token, r)  # as process_sample: at 1/r scale when that still covers the target
            b = time.perf_counter()
            small, geo = resize_image(rgb, (cfg.image_width, cfg.image_height), cfg.crop)
            camera_matrices(c, t.keyframe, ImageGeometry(geo.scale / r, geo.crop_top), (rgb.shape[1] * r, rgb.shape[0] * r))
            cc = time.perf_counter()
            sky_mask(small, cfg.sky)
            d = time.perf_counter()
            encode_jpeg(small, cfg.jpeg_quality)
            e = time.perf_counter()
            sec["cameras: decode (at 1/r scale)"] += b - a
            sec["cameras: resize"] += cc - b
            sec["cameras: sky mask"] += d - cc
            sec["cameras: encode"] += e - d
        a = time.perf_counter()
        labels = load_occupancy(t.label_path, grid)
        target_counts(labels)
        sec["labels + tags"] += time.perf_counter() - a
    from pipelines.prep import process_sample
    from tacocc.cache.shards import write_shard

    rows = [process_sample(t, cfg) for t in tasks]
    out = Path(tempfile.mkdtemp(prefix="bench_prep_write_"))
    a = time.perf_counter()
    for i in range(0, len(rows), cfg.samples_per_shard):
        write_shard(out, i, rows[i: i + cfg.samples_per_shard], [], cfg.row_group_size)
    sec["write shards (Arrow, zstd, sha256)"] += time.perf_counter() - a
    shutil.rmtree(out, ignore_errors=True)
    return sec


def _shard_bytes(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(out.rglob("*.parquet"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--image-size", default="1600x900", help="camera size of the generated world (WxH)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the rows with the lidar loops in numpy")
    ap.add_argument("--repeat", type=int, default=3, help="runs of every row, interleaved; the fastest counts")
    ap.add_argument("--preset", choices=["tiny", "paper"], default="tiny", help="prep preset (paper: 1600x896 images)")
    ap.add_argument("--long-copies", type=int, default=4,
                    help="the at-scale rows' long run: the keyframes this many times over (default 4)")
    args = ap.parse_args()
    from pipelines.nuscenes_reader import build_tasks, open_nuscenes, read_splits
    from pipelines.prep import run_prep
    from pipelines.prep_config import PRESETS

    tmp = Path(tempfile.mkdtemp(prefix="bench_prep_"))
    data = args.data
    if data is None:
        from pipelines.synth.config import SynthConfig
        from pipelines.synth.generate import generate

        data = tmp / "synth"
        w, h = (int(v) for v in args.image_size.lower().split("x"))
        generate(SynthConfig(scenes=2, frames=8, sweeps=9, workers=2, image_width=w, image_height=h), data, show_progress=False)
    cfg = replace(PRESETS[args.preset](), samples_per_shard=4)  # 4 shards of 16 keyframes: work for 2 workers
    dataroot, occ = data / "nuscenes", data / "occupancy"
    nusc = open_nuscenes(dataroot, "v1.0-trainval")
    tasks = build_tasks(nusc, read_splits(dataroot, "v1.0-trainval"), None, occ, cfg.lidar.nsweeps)
    n = len(tasks)
    from pipelines.malloc import reuse_freed_memory

    reuse_freed_memory()  # this process runs the floor and the 1-worker prep: both as prep's workers
    floor_pass(tasks)  # warm the page cache so both passes read from memory
    from pipelines.prep import process_sample

    process_sample(tasks[0], cfg)  # numba's compiled loops loaded (or compiled, on a first run) before any clock
    # Every row runs --repeat times, the rows interleaved, and keeps its fastest run: the machines here
    # are shared, and a neighbour's burst slows one run, never speeds one up.
    best: dict = {}

    def keep_best(name: str, seconds: float) -> None:
        best[name] = min(best.get(name, float("inf")), seconds)

    def time_prep(subset, c, w: int, numba: bool = True):
        out = tmp / f"cache_{w}"
        with numpy_loops(not numba):
            t0 = time.perf_counter()
            run_prep(subset, c, out, {"bench": True}, workers=w, show_progress=False)
            seconds = time.perf_counter() - t0
        written = _shard_bytes(out)
        shutil.rmtree(out)
        return seconds, written

    # A longer run for the at-scale rows: the same keyframes again under other tokens (the files are
    # read again, from the page cache like the floor's). The keyframes it adds over the short run, per
    # second added, leave the pool's start-up out.
    long_tasks = tasks + [replace(t, token=f"{t.token}-copy{i}") for i in range(1, args.long_copies) for t in tasks]
    for _ in range(args.repeat):
        keep_best("floor: read lidar files + decode JPEGs", floor_pass(tasks))
        keep_best("floor, split over 2 processes", floor_pass_2(tasks))
        for w in args.workers:
            seconds, ours = time_prep(tasks, cfg, w)
            keep_best(f"tacocc-prep nuscenes, {w} worker(s)", seconds)
            if w > 1:
                keep_best(f"long: {w}", time_prep(long_tasks, cfg, w)[0])
            if not args.no_baseline:  # the baseline, on the same warm machine
                seconds, theirs = time_prep(tasks, cfg, w, numba=False)
                keep_best(f"tacocc-prep nuscenes, {w} worker(s), baseline: lidar loops in numpy", seconds)
                if w > 1:
                    keep_best(f"long: {w} numpy", time_prep(long_tasks, cfg, w, numba=False)[0])
                if theirs != ours:
                    raise SystemExit("the baseline wrote different shard bytes")
    floor, floor2 = best["floor: read lidar files + decode JPEGs"], best["floor, split over 2 processes"]
    rows = [(k, n / v) for k, v in best.items() if not k.startswith("long")]
    # At scale the pool's start-up (spawning, imports, numba's cache, OpenCV's tables) is spread over
    # hours: the keyframes the long run adds over the short one, divided by the time it adds. One worker
    # runs in this process and has no start-up to leave out.
    added = len(long_tasks) - n
    rows += [(f"tacocc-prep nuscenes, {w} workers, at scale (start-up left out)",
              added / max(best[f"long: {w}"] - best[f"tacocc-prep nuscenes, {w} worker(s)"], 1e-9))
             for w in args.workers if w > 1]
    if not args.no_baseline:
        rows += [(f"tacocc-prep nuscenes, {w} workers, at scale, baseline: lidar loops in numpy",
                  added / max(best[f"long: {w} numpy"]
                              - best[f"tacocc-prep nuscenes, {w} worker(s), baseline: lidar loops in numpy"], 1e-9))
                 for w in args.workers if w > 1]
    def fastest_stages(c) -> dict:
        runs = [stage_pass(tasks, c) for _ in range(args.repeat)]
        return {k: min(r[k] for r in runs) for k in runs[0]}

    stages = fastest_stages(cfg)
    with numpy_loops(True):
        base_stages = {} if args.no_baseline else fastest_stages(cfg)
    size = "x".join(str(v) for v in cv2.imread(tasks[0].cameras[0].path).shape[1::-1])
    print(f"\nprep on {n} synthetic keyframes (10 lidar files, 6 cameras at {size} each -> {cfg.image_width}x{cfg.image_height}, preset {args.preset}), "
          f"{os.cpu_count()} cpus, "
          f"fastest of {args.repeat} runs")
    print(f"{'':<86}{'keyframes/s':>14}{'x floor':>9}{'x 2-process floor':>19}")
    for name, rate in rows:
        print(f"{name:<86}{rate:>14.2f}{n / floor / rate:>9.1f}{n / floor2 / rate:>19.1f}")
    if not args.no_baseline:
        print("(the baseline's shards are byte-identical to ours)")
    total = sum(stages.values())
    print("\nwhere one worker's time goes:")
    for k, v in sorted(stages.items(), key=lambda kv: -kv[1]):
        print(f"  {k:<34}{1000 * v / n:>8.1f} ms/keyframe  {100 * v / total:>4.0f}%")
    for k, v in base_stages.items():
        if k.startswith("lidar: denoise") or k.startswith("lidar: voxelize"):
            print(f"  {'baseline: ' + k:<34}{1000 * v / n:>8.1f} ms/keyframe  (the same pass, lidar loops in numpy)")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
