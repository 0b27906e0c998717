"""The lidar branch on a lidar-like multi-sweep cloud: voxelization, forward, forward + backward.

    .venv/bin/python benchmarks/bench_lidar_branch.py [--points 150000] [--threads 2] [--repeat 3] [--preset tiny]
        [--device cpu]

The cloud is ray cast analytically (no data needed): a 32-beam spinning lidar (-30.7 to +10.7 deg,
1084 azimuths, as LIDAR_TOP) 1.84 m above a ground plane, in a street of building blocks (set-backs,
side streets), parked and moving cars, poles and porous tree canopies; 10 sweeps while driving at 8 m/s,
in the keyframe frame with a time-lag column; returns beyond 70 m are dropped and ``--points`` of them
kept at random. Dense near the car, sparse far away: of the 293k returns, 150k fill 49k voxels of
0.1 m and 20k of the tiny input grid's 0.25 x 0.25 x 0.5 m (all 293k: 71k and 25k).

Rows: ``dynamic_voxelize`` (ours, torch) beside ``tacocc_prep.lidar.voxelize`` (numpy hard voxelization
of the cache, at most 10 points per voxel) on the same input grid as the baseline; the branch's forward
(train mode) and forward + backward, median of ``--repeat`` runs after a warm-up. The encoder's
rulebooks are rebuilt on every run (a new cloud has new sites), so they are part of the timings.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import numpy as np
import torch

from tacocc.model.lidar_branch import LidarBranch, paper_lidar_branch, tiny_lidar_branch
from tacocc.ops.voxelize import dynamic_voxelize


def lidar_like_cloud(num_points: int, seed: int = 0, sweeps: int = 10) -> torch.Tensor:
    """(num_points, 5) float32 x, y, z, intensity, time_lag in the keyframe lidar frame (x right, y forward)."""
    rng = np.random.default_rng(seed)
    boxes, porosity = [], []  # axis-aligned boxes (lo, hi); porosity: chance a ray passes through

    def add(lo, hi, porous=0.0):
        boxes.append((lo, hi))
        porosity.append(porous)

    for side in (-1, 1):  # building blocks with set-backs and side streets
        y = -90.0
        while y < 90.0:
            depth, length = rng.uniform(10, 30), rng.uniform(12, 40)
            front = rng.uniform(9, 25)
            x0, x1 = (front, front + depth) if side > 0 else (-front - depth, -front)
            add((x0, y, -1.84), (x1, y + length, rng.uniform(6, 25)))
            y += length + rng.uniform(0, 12)
    for y in np.arange(-70.0, 70.0, 9.0):  # parked cars, both kerbs, with gaps
        for side in (-1, 1):
            if rng.random() < 0.6:
                x = side * 6.5
                add((x - 0.95, y, -1.84), (x + 0.95, y + 4.5, -0.24))
    for _ in range(8):  # moving traffic
        x, y = rng.uniform(-4.0, 4.0), rng.uniform(-60.0, 60.0)
        if abs(y) > 5:
            add((x - 0.95, y, -1.84), (x + 0.95, y + 4.5, -0.2))
    for y in np.arange(-70.0, 70.0, 12.0):  # poles and trees (porous canopies)
        for x in (-8.2, 8.2):
            add((x - 0.1, y - 0.1, -1.84), (x + 0.1, y + 0.1, 5.0))
            r = rng.uniform(1.5, 3.0)
            add((x - r, y + 6 - r, 1.0), (x + r, y + 6 + r, 1.0 + 2 * r), porous=0.85)
    lo = np.array([b[0] for b in boxes])
    hi = np.array([b[1] for b in boxes])
    porous = np.array(porosity)
    elevation = np.radians(np.linspace(-30.67, 10.67, 32))
    azimuth = np.linspace(0.0, 2 * np.pi, 1084, endpoint=False)
    clouds = []
    for s in range(sweeps):
        lag = 0.05 * s
        origin = np.array([0.0, -8.0 * lag, 0.0])
        el, az = np.meshgrid(elevation, azimuth + rng.uniform(0, 2 * np.pi / 1084), indexing="ij")
        d = np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1).reshape(-1, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ground = np.where(d[:, 2] < 0, (-1.84 - origin[2]) / d[:, 2], np.inf)
            inv = 1.0 / d
            t0 = (lo[None] - origin) * inv[:, None]
            t1 = (hi[None] - origin) * inv[:, None]
        t_near = np.nanmax(np.minimum(t0, t1), axis=2)
        t_far = np.nanmin(np.maximum(t0, t1), axis=2)
        hit = (t_near <= t_far) & (t_far > 0) & (rng.random(t_near.shape) >= porous)
        # a porous canopy returns from somewhere inside it, a solid box from its surface
        t_hit = np.maximum(t_near, 0.0) + (porous > 0) * rng.random(t_near.shape) * (t_far - np.maximum(t_near, 0.0))
        t = np.minimum(t_ground, np.where(hit, t_hit, np.inf).min(axis=1))
        keep = np.isfinite(t) & (t < 70.0) & (rng.random(t.shape) > 0.1)  # 10 % dropouts
        xyz = origin + d[keep] * (t[keep, None] + rng.normal(0, 0.02, (int(keep.sum()), 1)))
        intensity = np.clip(rng.gamma(2.0, 12.0, len(xyz)), 0, 255)
        clouds.append(np.column_stack([xyz, intensity, np.full(len(xyz), lag)]))
    cloud = np.concatenate(clouds)
    idx = rng.choice(len(cloud), size=min(num_points, len(cloud)), replace=False)
    return torch.from_numpy(cloud[np.sort(idx)].astype(np.float32))


def timed(fn, repeat: int) -> float:
    sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
    fn()
    ts = []
    for _ in range(repeat):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=150_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--preset", choices=("tiny", "paper"), default="tiny")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (the numpy baseline stays on the CPU)")
    args = ap.parse_args()
    device = torch.device(args.device)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = tiny_lidar_branch() if args.preset == "tiny" else paper_lidar_branch()
    model = LidarBranch(cfg).to(device).train()
    points_cpu = lidar_like_cloud(args.points)
    points = points_cpu.to(device)
    coords, _, _ = dynamic_voxelize([points], cfg.input_grid)
    out = model([points])
    print(
        f"torch {torch.__version__}, {args.threads} threads, float32, {device}; preset {args.preset}: "
        f"input {cfg.input_shape} -> output {cfg.out_shape}, {sum(p.numel() for p in model.parameters())} params"
    )
    print(
        f"{len(points)} points, {coords.shape[0]} input voxels, {out.coords.shape[0]} output voxels, "
        f"{out.features.shape[1]} channels"
    )

    from tacocc_prep.lidar import voxelize  # the baseline; pipelines is not a tacocc dependency

    grid = cfg.input_grid
    pts_np = points_cpu.numpy()
    rows = [
        ("voxelize: numpy hard (tacocc_prep.lidar, baseline)", timed(lambda: voxelize(pts_np, grid, 10), args.repeat)),
        ("voxelize: prep's, every point (tacocc_prep.lidar)", timed(lambda: voxelize(pts_np, grid), args.repeat)),
        ("voxelize: dynamic_voxelize (ours)", timed(lambda: dynamic_voxelize([points], grid), args.repeat)),
        ("branch forward (train mode)", timed(lambda: model([points]), args.repeat)),
    ]

    def fwd_bwd() -> None:
        model.zero_grad(set_to_none=True)
        model([points]).features.square().mean().backward()

    rows.append(("branch forward + backward", timed(fwd_bwd, args.repeat)))
    with torch.no_grad():
        model.eval()
        rows.append(("branch forward (eval, no_grad)", timed(lambda: model([points]), args.repeat)))
    print(f"{'step':<52} {'median s':>9} {'points/s':>12}")
    for name, t in rows:
        print(f"{name:<52} {t:>9.3f} {len(points) / t:>12,.0f}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10
    print(f"peak resident memory of the process: {peak:.0f} MiB")


if __name__ == "__main__":
    main()
