"""Benchmark: the denoiser on the synthetic world's realistic lidar (hidden truth) and on real
SemanticKITTI scans (per-point labels), the previous rule beside the current one, in the same run.

    python benchmarks/bench_lidar.py [--data DIR | --scenes 4 --frames 4 --seed 2] [--real DIR] [--no-timing]

Rules: "before" is the rule prep used until now (``r = max(0.03, 0.018 d)``, 2 neighbours, whatever the
sensor and the sweeps, no mirror-ghost test); "now" is ``LidarConfig``'s default: the slope from the
sensor (``outlier_slope``), the neighbour count from the sweeps (``outlier_neighbors``) and the
``below_ground`` test.

Synthetic (a `tacocc-prep synth` output, default: generated into a temporary folder with 9 sweeps; seed
2 draws all three weathers): every keyframe with 1 sweep and with 10, counted inside the grid's range:
the injected returns removed (clutter from rain and dust, mirror ghosts, both), the real returns kept
(all, and beyond 30 m). Then ms per keyframe of the denoiser (10 sweeps) with the numba loops, their
numpy twins and the open3d kNN search, which must decide every point the same (checked).

Real (``--real``, the real-data folder): each SemanticKITTI scan (HDL-64E, one sweep, the kitti preset's
sensor and ground height) over its whole extent (the rule alone: the preset's grid would crop most of
the ghosts, which lie far below the road): the labelled returns kept (label > 1), overall and per 10 m
band of range, and the points SemanticKITTI labels ``outlier`` (raw class 1) removed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from tacocc_prep.lidar import REASONS, LidarConfig, aggregate_refs, denoise, denoise_points  # noqa: E402

WHOLE_SCAN = (-100.0, -100.0, -40.0, 100.0, 100.0, 40.0)


def before_rule(cfg: LidarConfig) -> LidarConfig:
    """The rule prep used before: one radius for every sensor and sweep count, no ghost test."""
    return replace(cfg, outlier_radius=0.03, outlier_radius_per_m=0.018, outlier_min_neighbors=2, ghost_margin=1e9)


# --- synthetic -------------------------------------------------------------------------------------
def _truth(root: Path, agg) -> np.ndarray:
    out = np.zeros((len(agg.points), 3), np.uint8)
    for f, name in enumerate(agg.files):
        t = np.load(root / "ground_truth" / "lidar" / (Path(name).name + ".npy"))
        rows = agg.source_file == f
        out[rows, : t.shape[1]] = t[agg.source_index[rows]]
    return out


def synthetic(root: Path, timing: bool) -> None:
    from tacocc_prep.nuscenes_reader import build_tasks, open_nuscenes, read_splits

    nusc = open_nuscenes(root / "nuscenes", "v1.0-trainval")
    tasks = build_tasks(nusc, read_splits(root / "nuscenes", "v1.0-trainval"), None, root / "occupancy", 10)
    print(f"\nsynthetic world: {len(tasks)} keyframes of {root}, the HDL-32E with the real sensor's effects\n")
    print(
        "| sweeps | rule | neighbours within r(d) | clutter removed | ghosts removed | injected removed | "
        "real kept | real kept beyond 30 m |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for nsweeps in (1, 10):
        now = LidarConfig(nsweeps=nsweeps)
        for name, cfg in (("before", before_rule(now)), ("now", now)):
            lower, upper = np.asarray(cfg.pc_range[:3]), np.asarray(cfg.pc_range[3:])
            acc = np.zeros(10)
            for t in tasks:
                agg = aggregate_refs(t.sweeps, t.token, cfg)
                keep = denoise(agg, cfg).keep
                truth = _truth(root, agg)
                inside = np.all((agg.points[:, :3] >= lower) & (agg.points[:, :3] < upper), axis=1)
                real = (truth[:, 0] == 0) & inside
                far = real & (np.linalg.norm(agg.points[:, :3], axis=1) > 30)
                clutter, ghost = (truth[:, 2] == 1) & inside, (truth[:, 2] == 2) & inside
                injected = (truth[:, 0] == 1) & inside
                acc += [
                    (~keep[clutter]).sum(),
                    clutter.sum(),
                    (~keep[ghost]).sum(),
                    ghost.sum(),
                    (~keep[injected]).sum(),
                    injected.sum(),
                    keep[real].sum(),
                    real.sum(),
                    keep[far].sum(),
                    far.sum(),
                ]
            rule = f"{cfg.outlier_neighbors} within max({cfg.outlier_radius:g}, {cfg.outlier_slope:.3f} d)"
            print(
                f"| {nsweeps} | {name} | {rule} | {acc[0] / acc[1]:.3f} ({int(acc[1])}) | {acc[2] / max(acc[3], 1):.3f} "
                f"({int(acc[3])}) | **{acc[4] / acc[5]:.3f}** | **{acc[6] / acc[7]:.4f}** | {acc[8] / max(acc[9], 1):.4f} |"
            )
    if not timing:
        return
    cfg = LidarConfig()
    runs = {
        "numba loops": dict(compiled=True),
        "numpy twins": dict(compiled=False),
        "open3d kNN search": dict(cfg=replace(cfg, outlier_search="open3d")),
    }
    times = defaultdict(list)
    aggs = [aggregate_refs(t.sweeps, t.token, cfg) for t in tasks]
    denoise(aggs[0], cfg)  # numba's loops loaded before any clock
    for i, agg in enumerate(aggs):
        out = {}
        order = list(runs.items())
        for name, kw in order[i % 3 :] + order[: i % 3]:  # rotate who runs first: the machine is shared
            c = kw.get("cfg", cfg)
            t0 = time.perf_counter()
            out[name] = denoise(agg, c, compiled=kw.get("compiled")).reason
            times[name].append(time.perf_counter() - t0)
        for name in out:
            if not np.array_equal(out[name], out["numba loops"]):
                raise SystemExit(
                    f"{tasks[i].token}: the {name} decided {int((out[name] != out['numba loops']).sum())} "
                    f"points differently"
                )
    print(
        f"\ndenoise, 10 sweeps ({np.mean([len(a.points) for a in aggs]) / 1e3:.0f}k points), ms per keyframe (median; "
        "the three decided every point the same):\n"
    )
    for name in runs:
        print(f"| {name} | {1e3 * float(np.median(times[name])):.1f} |")


# --- real --------------------------------------------------------------------------------------------
def real(root: Path) -> None:
    from tacocc_prep.prep_config import for_preset

    now = replace(for_preset("kitti").lidar, pc_range=WHOLE_SCAN)
    rules = (("before", before_rule(now)), ("now", now))
    seqs = sorted((root / "semantickitti" / "sequences").iterdir())
    print(f"\nreal SemanticKITTI scans (HDL-64E, one sweep, the whole scan), {len(seqs)} scans\n")
    bands = [(b, b + 10) for b in range(0, 50, 10)]
    print(
        "| scan | rule | labelled points kept | worst 10 m band | "
        + " | ".join(f"{a}-{b} m" for a, b in bands)
        + " | outliers removed (ghosts below the road) |"
    )
    print("|---|---|---|---|" + "---|" * len(bands) + "---|")
    total = defaultdict(lambda: np.zeros(4))
    for seq in seqs:
        scan = np.fromfile(seq / "velodyne" / "000000.bin", dtype="<f4").reshape(-1, 4)
        label = np.fromfile(seq / "labels" / "000000.label", dtype="<u4") & 0xFFFF
        d = np.linalg.norm(scan[:, :3], axis=1)
        for name, cfg in rules:
            res = denoise_points(scan, cfg, lidar_to_ego=np.eye(4))
            judged = np.isin(res.reason, [0, 1 + REASONS.index("outlier"), 1 + REASONS.index("below_ground")])
            labelled = (label > 1) & judged
            outlier = label == 1
            cells = []
            worst = 1.0
            for a, b in bands:
                m = labelled & (d >= a) & (d < b)
                kept = res.keep[m].mean() if m.sum() >= 50 else float("nan")
                worst = min(worst, kept) if m.sum() >= 50 else worst
                cells.append(f"{kept:.4f}")
            ghosts = (res.reason[outlier] == 1 + REASONS.index("below_ground")).sum()
            removed = (~res.keep[outlier]).sum()
            total[name] += [res.keep[labelled].sum(), labelled.sum(), removed, outlier.sum()]
            print(
                f"| {seq.name} | {name} | {res.keep[labelled].mean():.4f} | {worst:.4f} | "
                + " | ".join(cells)
                + f" | {removed} / {outlier.sum()} ({ghosts}) |"
            )
    for name, _ in rules:
        k, n, r, o = total[name]
        print(
            f"| all | {name} | **{k / n:.4f}** | | " + " | ".join("" for _ in bands) + f" | **{int(r)} / {int(o)}** |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    ap.add_argument("--data", type=Path, help="an existing `tacocc-prep synth` output (else one is generated)")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--seed", type=int, default=2, help="seed 2 draws all three weathers in 3 scenes")
    ap.add_argument("--real", type=Path, help="the real-data folder (holds semantickitti/sequences/)")
    ap.add_argument("--no-timing", action="store_true", help="skip the denoiser's timing rows")
    ap.add_argument("--skip-synthetic", action="store_true")
    args = ap.parse_args()
    tmp = None
    try:
        if not args.skip_synthetic:
            data = args.data
            if data is None:
                from tacocc_prep.synth.config import SynthConfig
                from tacocc_prep.synth.nuscenes.write import generate

                tmp = Path(tempfile.mkdtemp(prefix="bench_lidar_"))
                data = tmp / "data"
                generate(
                    SynthConfig(
                        scenes=args.scenes,
                        frames=args.frames,
                        sweeps=9,
                        seed=args.seed,
                        image_width=64,
                        image_height=36,
                        workers=2,
                    ),
                    data,
                    show_progress=False,
                )
            synthetic(data, not args.no_timing)
        if args.real is not None:
            real(args.real)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
