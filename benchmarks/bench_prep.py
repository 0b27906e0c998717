"""Benchmark: `tacocc-prep nuscenes` per keyframe, stage by stage, and keyframes/s per worker, for the
code of a git ref ("before", default ``main``) and the working tree ("after"), in the same run, at the
``tiny`` and ``paper`` presets.

    python benchmarks/bench_prep.py [--data DIR] [--image-size 1600x900] [--presets tiny paper]
                                    [--before main] [--repeat 3] [--keep-caches DIR]
    # DIR: a `tacocc-prep synth` output; default: generate one with nuScenes-sized cameras (1600x900),
    # 2 scenes x 8 keyframes, 9 sweeps each

Each measurement runs in a fresh process (one worker: one core, OpenCV and BLAS single-threaded, freed
memory kept for reuse as prep's workers do): the before-ref's code is exported with ``git archive``
into a temporary folder and put first on that process's path, the same stage code times both. Both
read the same keyframes (the files in the page cache, warmed first); every measurement runs
``--repeat`` times with before and after alternating, and the fastest run counts (the machines here
are shared: a neighbour's burst slows a run, never speeds one up).

Stages (ms per keyframe): reading and aggregating the 10 lidar files, denoising, voxelizing, decoding
the six JPEGs, resizing, the sky masks (with their evidence, where the code has it: the horizon, the
lidar returns projected, the exposure of the six cameras), the JPEG encodes, the labels. "prep, one
worker" is the whole `run_prep` of all keyframes in one process, shard writing included, as keyframes/s.
Prep is compute-bound: it is judged per stage, not against a read-and-decode floor.

The cache that run writes is measured too: its bytes per keyframe, column by column (the Parquet column
chunks as stored, zstd included). ``--keep-caches DIR`` keeps each side's cache as
``DIR/<before|after>-<preset>`` (for ``bench_model.py --cache ... --baseline-cache ...``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from checkouts import tree_import_path  # noqa: E402

_LINKS: dict = {}  # tree -> its PYTHONPATH (a folder of links, made once)


# --- the measurement, run in a child process against whichever `pipelines` is first on the path ----
def _stage_pass(tasks, cfg) -> dict:
    """Seconds per stage over ``tasks``, stage by stage on one core."""
    import numpy as np

    from tacocc.cache.codec import encode_jpeg, encode_mask
    from tacocc.grid import GridSpec
    from tacocc.occupancy import load_occupancy
    from tacocc.targets import target_counts
    from tacocc_prep.cameras import ImageGeometry, camera_matrices, decode_factor, read_image, resize_image
    from tacocc_prep.lidar import aggregate_refs, denoise, voxelize
    from tacocc_prep.sky import sky_mask

    try:  # the evidence the sky mask takes, where this code has it
        from tacocc_prep.sky import sky_masks
        from tacocc_prep.sky_evidence import prep_evidence
    except ImportError:
        sky_masks = None
    sec = defaultdict(float)
    grid = GridSpec(tuple(cfg.label_range), tuple(cfg.label_voxel))
    for t in tasks:
        t0 = time.perf_counter()
        agg = aggregate_refs(t.sweeps, t.token, cfg.lidar)
        t1 = time.perf_counter()
        kept = denoise(agg, cfg.lidar)
        keep = kept.keep
        t2 = time.perf_counter()
        points = np.take(agg.points, np.flatnonzero(keep), axis=0)
        if hasattr(cfg, "voxel_grid"):  # on the preset's lidar input grid, every point
            voxelize(np.ascontiguousarray(points, np.float32), cfg.voxel_grid, cfg.max_points_per_voxel)
        else:  # before: the fixed 0.1 m grid, 10 points per voxel
            voxelize(points, cfg.lidar)
        t3 = time.perf_counter()
        sec["lidar: read + aggregate"] += t1 - t0
        sec["lidar: denoise"] += t2 - t1
        sec["lidar: voxelize"] += t3 - t2
        smalls, mats = [], []
        for c in t.cameras:
            a = time.perf_counter()
            r = decode_factor(c.width, c.height, cfg.image_width, cfg.image_height)
            rgb = read_image(c.path, t.token, r)
            b = time.perf_counter()
            small, geo = resize_image(rgb, (cfg.image_width, cfg.image_height), cfg.crop)
            mats.append(
                camera_matrices(
                    c, t.keyframe, ImageGeometry(geo.scale / r, geo.crop_top), (rgb.shape[1] * r, rgb.shape[0] * r)
                )
            )
            smalls.append(small)
            d = time.perf_counter()
            sec["cameras: decode"] += b - a
            sec["cameras: resize + matrices"] += d - b
        a = time.perf_counter()
        if sky_masks is not None and hasattr(kept, "surface_returns"):  # as process_sample calls it
            ev = prep_evidence(
                agg.points,
                [m[0] for m in mats],
                [m[1] for m in mats],
                t.keyframe.sensor_to_ego,
                cfg.lidar.ground_z,
                cfg.image_width,
                cfg.image_height,
                surfaces=kept.surface_returns,
                from_keyframe=agg.source_file == 0,
                sensor=cfg.lidar.sensor,
            )
            misses = {"lidar_misses": [e[2] for e in ev]} if len(ev[0]) > 2 else {}  # where the code has them
            for m in sky_masks(
                smalls, cfg.sky, horizon_rows=[e[0] for e in ev], lidar_pixels=[e[1] for e in ev], **misses
            ):
                encode_mask(m)
        elif sky_masks is not None:
            ev = prep_evidence(
                points,
                [m[0] for m in mats],
                [m[1] for m in mats],
                t.keyframe.sensor_to_ego,
                cfg.lidar.ground_z,
                cfg.image_width,
                cfg.image_height,
            )
            for m in sky_masks(smalls, cfg.sky, horizon_rows=[e[0] for e in ev], lidar_pixels=[e[1] for e in ev]):
                encode_mask(m)
        else:
            for small in smalls:
                encode_mask(sky_mask(small, cfg.sky))
        b = time.perf_counter()
        for small in smalls:
            encode_jpeg(small, cfg.jpeg_quality)
        c = time.perf_counter()
        sec["cameras: sky masks (+ evidence)"] += b - a
        sec["cameras: encode"] += c - b
        a = time.perf_counter()
        target_counts(load_occupancy(t.label_path, grid))
        sec["labels + tags"] += time.perf_counter() - a
    return sec


def child(args) -> None:
    """Measure once and print a JSON line: {"stages": {name: ms per keyframe}, "prep": keyframes/s}."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import cv2

    cv2.setNumThreads(1)
    from dataclasses import replace

    from tacocc_prep.malloc import reuse_freed_memory
    from tacocc_prep.nuscenes_reader import build_tasks, open_nuscenes, read_splits
    from tacocc_prep.prep import process_sample, run_prep

    try:
        from tacocc_prep.prep_config import for_preset
    except ImportError:  # a baseline checkout from before tacocc.presets
        from tacocc_prep.prep_config import PRESETS

        def for_preset(name):
            return PRESETS[name]()

    reuse_freed_memory()
    cfg = replace(for_preset(args.preset), samples_per_shard=4)
    dataroot = args.data / "nuscenes"
    nusc = open_nuscenes(dataroot, "v1.0-trainval")
    tasks = build_tasks(nusc, read_splits(dataroot, "v1.0-trainval"), None, args.data / "occupancy", cfg.lidar.nsweeps)
    process_sample(tasks[0], cfg)  # numba's loops loaded (compiled on a first run) before any clock
    _stage_pass(tasks[:1], cfg)
    sec = _stage_pass(tasks, cfg)
    out = Path(tempfile.mkdtemp(prefix="bench_prep_"))
    t0 = time.perf_counter()
    run_prep(tasks, cfg, out / "cache", {"bench": True}, workers=1, show_progress=False)
    seconds = time.perf_counter() - t0
    n = len(tasks)
    columns = column_bytes(out / "cache", n)
    if args.keep:
        shutil.rmtree(args.keep, ignore_errors=True)
        shutil.move(str(out / "cache"), args.keep)
    shutil.rmtree(out, ignore_errors=True)
    print(
        json.dumps(
            {"stages": {k: 1e3 * v / n for k, v in sec.items()}, "prep": n / seconds, "keyframes": n, "bytes": columns}
        )
    )


def column_bytes(cache: Path, keyframes: int) -> dict:
    """{column: stored bytes per keyframe} over the cache's shards (a list column's chunks under its name)."""
    import pyarrow.parquet as pq

    total = defaultdict(int)
    for shard in sorted(cache.glob("*.parquet")):
        meta = pq.ParquetFile(shard).metadata
        for rg in range(meta.num_row_groups):
            group = meta.row_group(rg)
            for c in range(group.num_columns):
                chunk = group.column(c)
                total[chunk.path_in_schema.split(".")[0]] += chunk.total_compressed_size
    return {k: v / keyframes for k, v in total.items()}


# --- the driver ------------------------------------------------------------------------------------
def _export(ref: str, into: Path) -> Path:
    """The ref's ``tacocc`` and ``pipelines`` packages, exported into ``into``."""
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", ref, "tacocc", "pipelines"], check=True, capture_output=True
    ).stdout
    into.mkdir(parents=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def _measure(path_first: Path, data: Path, preset: str, keep=None) -> dict:
    if path_first not in _LINKS:
        _LINKS[path_first] = tree_import_path(path_first, Path(tempfile.mkdtemp(prefix="tacocc-links-")))
    env = dict(os.environ, PYTHONPATH=_LINKS[path_first], OPENBLAS_NUM_THREADS="1")
    res = subprocess.run(
        [sys.executable, __file__, "--child", "--data", str(data), "--presets", preset]
        + ([] if keep is None else ["--keep", str(keep)]),
        env=env,
        capture_output=True,
        text=True,
        cwd=str(path_first),
    )
    if res.returncode != 0:
        raise SystemExit(f"measurement in {path_first} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    ap.add_argument("--data", type=Path, default=None, help="a tacocc-prep synth output (default: generate one)")
    ap.add_argument("--image-size", default="1600x900", help="camera size of the generated world (WxH)")
    ap.add_argument("--presets", nargs="+", choices=["tiny", "paper"], default=["tiny", "paper"])
    ap.add_argument("--before", default="main", help="git ref of the code to compare with")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each measurement; the fastest counts")
    ap.add_argument("--keep-caches", type=Path, default=None, help="keep each side's cache as DIR/<side>-<preset>")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--keep", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        args.preset = args.presets[0]
        return child(args)

    tmp = Path(tempfile.mkdtemp(prefix="bench_prep_"))
    try:
        data = args.data
        if data is None:
            sys.path.insert(0, str(REPO))
            from tacocc_prep.synth.config import SynthConfig
            from tacocc_prep.synth.nuscenes.write import generate

            data = tmp / "synth"
            w, h = (int(v) for v in args.image_size.lower().split("x"))
            generate(
                SynthConfig(scenes=2, frames=8, sweeps=9, workers=2, image_width=w, image_height=h),
                data,
                show_progress=False,
            )
        before = _export(args.before, tmp / "before")
        sides = [(f"before ({args.before})", before), ("after (this tree)", REPO)]
        side_dirs = {sides[0][0]: "before", sides[1][0]: "after"}
        for f in data.rglob("*"):  # the page cache warm for both
            if f.is_file():
                f.read_bytes()
        best = {}
        for r in range(args.repeat):
            for preset in args.presets:
                for name, root in sides:
                    keep = None
                    if args.keep_caches is not None and r == 0:
                        keep = args.keep_caches.resolve() / f"{side_dirs[name]}-{preset}"
                        keep.parent.mkdir(parents=True, exist_ok=True)
                    m = _measure(root, data, preset, keep)
                    key = (preset, name)
                    if key not in best:
                        best[key] = m
                    else:  # the fastest of each number
                        old = best[key]
                        old["prep"] = max(old["prep"], m["prep"])
                        old["stages"] = {k: min(v, m["stages"].get(k, v)) for k, v in old["stages"].items()}
        cams = next(iter(best.values()))["keyframes"]
        print(
            f"\nprep per keyframe on {cams} synthetic keyframes (10 lidar files, 6 cameras at {args.image_size}), "
            f"one worker, {os.cpu_count()} cpus (shared machine), fastest of {args.repeat}"
        )
        for preset in args.presets:
            b, a = best[(preset, sides[0][0])], best[(preset, sides[1][0])]
            print(f"\npreset {preset}:\n")
            print(f"| ms per keyframe | {sides[0][0]} | {sides[1][0]} | after / before |")
            print("|---|---|---|---|")
            total_b = total_a = 0.0
            for k in a["stages"]:
                vb, va = b["stages"].get(k, float("nan")), a["stages"][k]
                total_b += vb
                total_a += va
                print(f"| {k} | {vb:.1f} | {va:.1f} | {va / vb:.2f} |")
            print(f"| sum of the stages | {total_b:.1f} | {total_a:.1f} | {total_a / total_b:.2f} |")
            print(
                f"| **prep, one worker (keyframes/s, shards written)** | {b['prep']:.2f} | {a['prep']:.2f} | "
                f"{a['prep'] / b['prep']:.2f} |"
            )
            print(f"\ncache bytes per keyframe, preset {preset} (as stored: zstd, JPEG, PNG):\n")
            print(f"| column | {sides[0][0]} | {sides[1][0]} | after / before |")
            print("|---|---|---|---|")
            names = list(b["bytes"]) + [k for k in a["bytes"] if k not in b["bytes"]]
            for k in sorted(names, key=lambda k: -max(b["bytes"].get(k, 0), a["bytes"].get(k, 0))):
                vb, va = b["bytes"].get(k, 0.0), a["bytes"].get(k, 0.0)
                if max(vb, va) >= 1000:  # the small columns are summed below
                    print(f"| {k} | {vb:,.0f} | {va:,.0f} | {va / vb if vb else float('nan'):.3f} |")
            small = [k for k in names if max(b["bytes"].get(k, 0), a["bytes"].get(k, 0)) < 1000]
            small_b, small_a = (sum(side["bytes"].get(k, 0.0) for k in small) for side in (b, a))
            print(
                f"| the other columns (under 1 kB each) | {small_b:,.0f} | {small_a:,.0f} | {small_a / small_b:.3f} |"
            )
            tb, ta = sum(b["bytes"].values()), sum(a["bytes"].values())
            print(f"| **all columns** | **{tb:,.0f}** | **{ta:,.0f}** | {ta / tb:.3f} |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
