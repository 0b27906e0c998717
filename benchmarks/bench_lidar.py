"""Benchmark: the lidar prep on a synthetic world, measured against its hidden ground truth.

Issue target: the denoiser removes >= 0.90 of the injected spurious returns and keeps >= 0.99 of the
real points (both counted inside the grid's range). Prints, per weather (``ground_truth/scenes.json``
gives each scene's), noise recall and real kept for our range-adaptive filter and for open3d's
one-radius and statistical filters on the same points; then ms per keyframe for reading the files (the
floor), aggregation (which reads them), denoising and voxelization. The baselines run on the same
keyframes in the same pass, and must give the same output (checked): the numpy twins of the numba loops
(``compiled=False``, the previous implementation), denoising with ``outlier_search="open3d"`` (the search
before that: open3d's kNN) and ``voxelize`` with a stable argsort (before that).

    python benchmarks/bench_lidar.py [--data DIR | --scenes 4 --frames 4 --sweeps 9 --seed 2] [--no-compare]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Callable, Dict, List

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from pipelines.lidar import LidarConfig, LidarVoxels, aggregate_sweeps, denoise, voxelize  # noqa: E402
from pipelines.lidar_denoise import REASONS  # noqa: E402
from pipelines.open3d_import import import_open3d  # noqa: E402

OUTLIER = 1 + REASONS.index("outlier")


def _open3d_filter(kind: str, **kw) -> Callable[[np.ndarray], np.ndarray]:
    """An open3d filter as (M, 3) points -> (M,) bool kept."""
    o3d = import_open3d()

    def run(xyz: np.ndarray) -> np.ndarray:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
        fn = cloud.remove_radius_outlier if kind == "radius" else cloud.remove_statistical_outlier
        _, idx = fn(**kw)
        keep = np.zeros(len(xyz), bool)
        keep[np.asarray(idx, dtype=np.int64)] = True
        return keep

    return run


def _median_ms(values: List[float]) -> str:
    return f"{1e3 * float(np.median(values)):.1f}"


def _voxelize_before(points: np.ndarray, cfg: LidarConfig) -> LidarVoxels:
    """``voxelize`` as it was before (stable argsort, float64 copy), the baseline of its timing row."""
    pts = np.asarray(points)
    grid = cfg.lidar_grid
    xyz = pts[:, :3].astype(np.float64)
    order_in = np.flatnonzero(np.all((xyz >= grid.lower) & (xyz < grid.upper), axis=1))
    ii = np.minimum(np.floor((xyz[order_in] - grid.lower) / grid.size).astype(np.int64), np.asarray(grid.shape) - 1)
    _, Y, Z = grid.shape
    keys = (ii[:, 0] * Y + ii[:, 1]) * Z + ii[:, 2]
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    rows = order_in[order]
    C = pts.shape[1]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    num_points = np.diff(np.r_[starts, len(keys)])
    rank = np.arange(len(keys)) - np.repeat(starts, num_points)
    used = rank < cfg.max_points_per_voxel
    voxel_of = np.repeat(np.arange(len(starts)), num_points)[used]
    counts = np.minimum(num_points, cfg.max_points_per_voxel)
    chosen = pts[rows[used]]
    features = np.empty((len(starts), C), dtype=np.float32)
    for c in range(C):
        features[:, c] = np.bincount(voxel_of, weights=chosen[:, c], minlength=len(starts)) / counts
    uk = keys[starts]
    coords = np.stack([uk // (Y * Z), (uk // Z) % Y, uk % Z], axis=1).astype(np.int32)
    return LidarVoxels(coords, counts.astype(np.int32), num_points.astype(np.int32), features, grid)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="an existing `tacocc-prep synth` output (else one is generated)")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--sweeps", type=int, default=9)
    ap.add_argument("--seed", type=int, default=2, help="seed 2 draws all three weathers in 3 scenes")
    ap.add_argument("--no-compare", action="store_true", help="skip open3d's own filters (the slow rows)")
    args = ap.parse_args()

    from nuscenes.nuscenes import NuScenes

    tmp = None
    data = args.data
    if data is None:
        from pipelines.synth.config import SynthConfig
        from pipelines.synth.generate import generate

        tmp = Path(tempfile.mkdtemp(prefix="bench_lidar_"))
        data = tmp / "data"
        cfg = SynthConfig(scenes=args.scenes, frames=args.frames, sweeps=args.sweeps, seed=args.seed,
                          image_width=64, image_height=36, workers=2)
        generate(cfg, data, show_progress=False)
    try:
        nusc = NuScenes(version="v1.0-trainval", dataroot=str(data / "nuscenes"), verbose=False)
        weather = {s["name"]: (s["weather"], s["noise_rate"]) for s in json.load(open(data / "ground_truth" / "scenes.json"))}
        cfg = LidarConfig()
        base_cfg = replace(cfg, outlier_search="open3d")
        lower, upper = np.asarray(cfg.pc_range[:3]), np.asarray(cfg.pc_range[3:])
        others = {
            "open3d radius r=0.1 m, 2 nb": _open3d_filter("radius", nb_points=2, radius=0.1),
            "open3d radius r=0.3 m, 2 nb": _open3d_filter("radius", nb_points=2, radius=0.3),
            "open3d statistical 20 nb, 2 std": _open3d_filter("statistical", nb_neighbors=20, std_ratio=2.0),
        }
        if args.no_compare:
            others = {}
        method_names = [f"ours: r = max({cfg.outlier_radius:g}, {cfg.outlier_radius_per_m:g} d), "
                        f"{cfg.outlier_min_neighbors} nb"] + list(others)
        DENOISE = f"denoise ({cfg.outlier_search} search, numba loops)"
        NUMPY_DENOISE = "  baseline: denoise, the same in numpy (previous)"
        BASE_DENOISE = "  baseline: denoise, open3d search (before that)"
        VOXELIZE = "voxelize (0.1 m, 10 pts, numba loops)"
        NUMPY_VOXELIZE = "  baseline: voxelize in numpy (previous)"
        BASE_VOXELIZE = "  baseline: voxelize, stable argsort (before that)"
        # per (method, weather): removed noise, noise, kept real, real (inside the range)
        tally: Dict[tuple, np.ndarray] = defaultdict(lambda: np.zeros(4))
        times: Dict[str, List[float]] = defaultdict(list)
        reasons = np.zeros(len(REASONS) + 1)
        points_per_kf, voxels_per_kf = [], []
        keyframes = 0
        for sample in nusc.sample:
            w = weather[nusc.get("scene", sample["scene_token"])["name"]][0]
            t0 = time.perf_counter()
            agg = aggregate_sweeps(nusc, sample["token"], cfg)
            times["aggregate (reads + transforms)"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            for name in agg.files:
                np.fromfile(os.path.join(nusc.dataroot, name), dtype="<f4")
            times["floor: np.fromfile of the same files"].append(time.perf_counter() - t0)
            # Each step and its baselines back to back, rotating which runs first (the machine is noisy).
            out = {}
            denoisers = [(DENOISE, lambda: denoise(agg, cfg)),
                         (NUMPY_DENOISE, lambda: denoise(agg, cfg, compiled=False)),
                         (BASE_DENOISE, lambda: denoise(agg, base_cfg))]
            for name, fn in denoisers[keyframes % 3:] + denoisers[: keyframes % 3]:
                t0 = time.perf_counter()
                out[name] = fn()
                times[name].append(time.perf_counter() - t0)
            res = out[DENOISE]
            for name in (NUMPY_DENOISE, BASE_DENOISE):
                if not np.array_equal(out[name].reason, res.reason):
                    raise SystemExit(f"{sample['token']}: {name.strip()} decided "
                                     f"{int((out[name].reason != res.reason).sum())} points differently")
            kept_points = agg.points[res.keep]
            voxelizers = [(VOXELIZE, lambda: voxelize(kept_points, cfg)),
                          (NUMPY_VOXELIZE, lambda: voxelize(kept_points, cfg, compiled=False)),
                          (BASE_VOXELIZE, lambda: _voxelize_before(kept_points, cfg))]
            for name, fn in voxelizers[keyframes % 3:] + voxelizers[: keyframes % 3]:
                t0 = time.perf_counter()
                out[name] = fn()
                times[name].append(time.perf_counter() - t0)
            vox = out[VOXELIZE]
            for name in (NUMPY_VOXELIZE, BASE_VOXELIZE):
                if any(getattr(vox, f).tobytes() != getattr(out[name], f).tobytes()
                       for f in ("coords", "counts", "num_points", "features")):
                    raise SystemExit(f"{sample['token']}: {name.strip()} differs")
            keyframes += 1
            points_per_kf.append(len(agg.points))
            voxels_per_kf.append(len(vox.coords))
            reasons += np.bincount(res.reason, minlength=len(REASONS) + 1)

            flags = np.empty(len(agg.points), np.uint8)
            for f, name in enumerate(agg.files):
                truth = np.load(data / "ground_truth" / "lidar" / (Path(name).name + ".npy"))
                rows = agg.source_file == f
                flags[rows] = truth[agg.source_index[rows], 0]
            inside = np.all((agg.points[:, :3] >= lower) & (agg.points[:, :3] < upper), axis=1)
            noise, real = (flags == 1) & inside, (flags == 0) & inside
            # The other filters see the same points ours judges for isolation (steps 1-4 passed).
            judged = (res.reason == 0) | (res.reason == OUTLIER)
            kept = {method_names[0]: res.keep}
            for name, run in others.items():
                t0 = time.perf_counter()
                keep = np.zeros(len(agg.points), bool)
                keep[judged] = run(agg.points[judged, :3])
                times[f"  ({name})"].append(time.perf_counter() - t0)
                kept[name] = keep
            for name, keep in kept.items():
                for key in (w, "all"):
                    tally[name, key] += [(noise & ~keep).sum(), noise.sum(), (real & keep).sum(), real.sum()]

        rates = {w: r for w, r in weather.values()}
        print(f"\nlidar prep: {keyframes} keyframes of {data} ({cfg.nsweeps} sweeps each, "
              f"{np.mean(points_per_kf) / 1e3:.0f}k points, {np.mean(voxels_per_kf) / 1e3:.0f}k voxels), {os.cpu_count()} cpus")
        print(f"\n{'method':<36} {'weather':<8} {'noise rate':>10} {'noise pts':>10} {'recall':>7} {'real kept':>10}")
        for name in method_names:
            for key in sorted(k for (m, k) in tally if m == name):
                rn, n, kr, r = tally[name, key]
                rate = f"{rates[key]:.3f}" if key in rates else ""
                print(f"{name:<36} {key:<8} {rate:>10} {int(n):>10} {rn / n:>7.3f} {kr / r:>10.4f}")
        print("\npoints dropped per keyframe by reason (ours): "
              + ", ".join(f"{r} {reasons[i + 1] / keyframes:.0f}" for i, r in enumerate(REASONS))
              + f", kept {reasons[0] / keyframes:.0f}")
        print("(the numpy loops and the open3d search decided every point the same; both previous voxelizers matched "
              "byte for byte)")
        print(f"\n{'step':<46} {'ms/keyframe (median)':>20}")
        order = ["floor: np.fromfile of the same files", "aggregate (reads + transforms)", DENOISE, NUMPY_DENOISE,
                 BASE_DENOISE, VOXELIZE, NUMPY_VOXELIZE, BASE_VOXELIZE] + [f"  ({n})" for n in others]
        for step in order:
            print(f"{step:<46} {_median_ms(times[step]):>20}")
        lidar_now = sum(np.median(times[k]) for k in ("aggregate (reads + transforms)", DENOISE, VOXELIZE))
        lidar_numpy = sum(np.median(times[k])
                          for k in ("aggregate (reads + transforms)", NUMPY_DENOISE, NUMPY_VOXELIZE))
        lidar_before = sum(np.median(times[k]) for k in ("aggregate (reads + transforms)", BASE_DENOISE, BASE_VOXELIZE))
        floor = np.median(times["floor: np.fromfile of the same files"])
        print(f"{'lidar total (aggregate + denoise + voxelize)':<46} {1e3 * lidar_now:>20.1f}"
              f"   ({lidar_now / floor:.0f}x the floor; numpy loops {1e3 * lidar_numpy:.1f}, "
              f"{lidar_numpy / lidar_now:.1f}x slower; the baselines before {1e3 * lidar_before:.1f}, "
              f"{lidar_before / lidar_now:.1f}x)")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
