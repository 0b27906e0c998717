"""Our sparse conv vs dense torch conv3d on a lidar-like sparse volume.

    .venv/bin/python benchmarks/bench_sparse_conv.py [--threads 2] [--repeat 3]

Cases: a `tiny`-like lidar grid (100 x 100 x 8, 5 % of voxels active, 16 -> 16 channels) and the
nuScenes lidar grid (200 x 200 x 16 at 0.5 m, 5 % active, 16 -> 32 channels), batch 1. Times are the
median wall time of ``--repeat`` runs after one warm-up; "fwd+bwd" includes the backward pass for the
features and the weight. "rulebook" is the one-off cost of finding the pairs, which a network pays once
per set of sites (subsequent layers on the same sites reuse it from the tensor's cache); it is excluded
from the conv timings. The dense conv runs on the densified grid, zeros included.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from tacocc.ops.sparse_conv import (
    SparseVoxelTensor,
    sparse_conv3d,
    strided_rulebook,
    submanifold_conv3d,
    submanifold_rulebook,
)


def timed(fn, repeat):
    fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def make(shape, density, cin, seed=0):
    gen = torch.Generator().manual_seed(seed)
    # lidar-like: occupancy concentrated in the lower z layers
    z_prob = torch.linspace(2.0, 0.2, shape[2])
    z_prob = z_prob / z_prob.mean() * density
    mask = torch.rand((1,) + shape, generator=gen) < z_prob
    coords = torch.nonzero(mask)
    feats = torch.randn(coords.shape[0], cin, generator=gen)
    return SparseVoxelTensor(feats, coords, shape, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, float32, CPU")
    print(
        f"{'case':<28} {'op':<22} {'sites':>7} {'rulebook s':>10} {'ours fwd':>9} {'dense fwd':>9} "
        f"{'ours f+b':>9} {'dense f+b':>9} {'speed-up f+b':>12}"
    )
    for name, shape, cin, cout in (
        ("tiny-like 100x100x8", (100, 100, 8), 16, 16),
        ("nuScenes 200x200x16", (200, 200, 16), 16, 32),
    ):
        x = make(shape, 0.05, cin)
        gen = torch.Generator().manual_seed(1)
        w = torch.randn(3, 3, 3, cin, cout, generator=gen) * 0.1
        wd = w.permute(4, 3, 0, 1, 2).contiguous()
        dense = x.to_dense()
        for op in ("SubM 3x3x3", "SparseConv 3x3x3 s2 p1"):
            if op.startswith("SubM"):
                t_rb = timed(lambda: submanifold_rulebook(SparseVoxelTensor(x.features, x.coords, shape, 1)), 1)

                def sparse(f):
                    return submanifold_conv3d(x.replace_features(f), w).features

                def dense_op(d):
                    return F.conv3d(d, wd, padding=1)
            else:
                t_rb = timed(lambda: strided_rulebook(SparseVoxelTensor(x.features, x.coords, shape, 1), 3, 2, 1), 1)

                def sparse(f):
                    return sparse_conv3d(x.replace_features(f), w, stride=2, padding=1).features

                def dense_op(d):
                    return F.conv3d(d, wd, stride=2, padding=1)

            sparse(x.features)  # fills the rulebook cache
            t_sf = timed(lambda: sparse(x.features), args.repeat)
            t_df = timed(lambda: dense_op(dense), args.repeat)

            def sparse_fb():
                f = x.features.clone().requires_grad_(True)
                wr = w.clone().requires_grad_(True)
                out = (
                    submanifold_conv3d(x.replace_features(f), wr)
                    if op.startswith("SubM")
                    else sparse_conv3d(x.replace_features(f), wr, stride=2, padding=1)
                ).features
                out.sum().backward()

            def dense_fb():
                d = dense.clone().requires_grad_(True)
                wr = wd.clone().requires_grad_(True)
                out = F.conv3d(d, wr, padding=1) if op.startswith("SubM") else F.conv3d(d, wr, stride=2, padding=1)
                out.sum().backward()

            t_sfb = timed(sparse_fb, args.repeat)
            t_dfb = timed(dense_fb, args.repeat)
            print(
                f"{name:<28} {op:<22} {x.coords.shape[0]:7d} {t_rb:10.4f} {t_sf:9.4f} {t_df:9.4f} "
                f"{t_sfb:9.4f} {t_dfb:9.4f} {t_dfb / t_sfb:11.1f}x"
            )


if __name__ == "__main__":
    main()
