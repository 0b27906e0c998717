"""LSS pooling (tacocc.ops.lss.voxel_pool) against baselines, and the tiny image branch's forward time.

    .venv/bin/python benchmarks/bench_lss.py [--threads 2] [--repeat 3] [--paper]

Pooling rows:
  * ``small``: 1 x 2 cameras x 8 bins x 4 x 8 pixels, C=16, a 16 x 16 x 4 grid: ours vs a naive
    per-point Python loop (forward only; the loop is the test suite's reference).
  * ``tiny``: 6 cameras x 50 bins x 9 x 16, C=32, 100 x 100 x 8 (the tiny preset): forward + backward,
    ours vs "plain autograd" (the same gather, multiply and one ``index_add_``, differentiated by
    autograd, which keeps the (points, C) gathered context alive for the backward pass).
  * ``paper`` (with ``--paper``): 6 x 119 x 56 x 100, C=64, 128 x 128 x 16: as ``tiny``.
Then the tiny preset's ImageBranch (ResNet-18, 6 cameras of 144 x 256, batch 1): eval forward under
``no_grad``, the view transform's share of it (frustum_points + voxel_pool alone), and a training
forward + backward.

Each row runs in a fresh process. Time: the best of ``--repeat`` runs after a warm-up (other jobs on a
shared machine only add to a run, and stalled thread pools add up to 100 ms to one call). "peak MiB": growth
of the resident set size over its value before one warm call, sampled every millisecond (as in
bench_knn.py). "max |diff|": largest difference of the pooled volume from the first row of its case.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from memory import in_fresh_process, measure  # benchmarks/memory.py

CAMERA_YAWS = (0.0, -55.0, 55.0, -110.0, 110.0, 180.0)  # nuScenes-like ring, degrees about +z


def camera_rig(num: int, H: int, W: int) -> torch.Tensor:
    """(1, num, 4, 4) lidar -> image for a ring of cameras 1.6 m up, fx = 0.79 W (about 65 deg across)."""
    axes = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    mats = []
    for yaw in CAMERA_YAWS[:num]:
        a = np.deg2rad(yaw)
        rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        rot = axes @ rz.T
        T = np.eye(4)
        T[:3, :3] = rot
        T[:3, 3] = -rot @ np.array([0.0, 0.0, 1.6])
        V = np.eye(4)
        V[:3, :3] = [[0.79 * W, 0.0, W / 2], [0.0, 0.79 * W, H / 2], [0.0, 0.0, 1.0]]
        mats.append(V @ T)
    return torch.tensor(np.stack(mats)[None], dtype=torch.float32)


CASES = {  # N, D (bins from 1 m at 'step'), Hf, Wf, C, grid (range, voxel)
    "small": dict(N=2, D=8, step=4.0, hf=4, wf=8, C=16, rng=(-16.0, -16.0, -4.0, 16.0, 16.0, 4.0), vox=(2.0, 2.0, 2.0)),
    "tiny": dict(
        N=6, D=50, step=1.0, hf=9, wf=16, C=32, rng=(-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), vox=(1.0, 1.0, 1.0)
    ),
    "paper": dict(
        N=6,
        D=119,
        step=0.5,
        hf=56,
        wf=100,
        C=64,
        rng=(-50.0, -50.0, -5.0, 50.0, 50.0, 3.0),
        vox=(100 / 128, 100 / 128, 0.5),
    ),
}


def _naive(points, probs, context, grid):
    """One Python iteration per frustum point (the test suite's reference loop)."""
    import math

    B, N, D, hf, wf, _ = points.shape
    X, Y, Z = grid.shape
    vol = torch.zeros(B, context.shape[2], X, Y, Z)
    lo, size = grid.lower, grid.size
    pts = points.tolist()
    for b in range(B):
        for n in range(N):
            for d in range(D):
                for i in range(hf):
                    for j in range(wf):
                        p = pts[b][n][d][i][j]
                        idx = [math.floor((p[a] - lo[a]) / size[a]) for a in range(3)]
                        if all(0 <= idx[a] < (X, Y, Z)[a] for a in range(3)):
                            vol[b, :, idx[0], idx[1], idx[2]] += probs[b, n, d, i, j] * context[b, n, :, i, j]
    return vol


def _plain_autograd(points, probs, context, grid):
    """voxel_pool's indexing with the products left to autograd (no custom backward)."""
    from tacocc.ops.lss import _voxel_rows

    B, N, D, hf, wf, _ = points.shape
    C = context.shape[2]
    X, Y, Z = grid.shape
    kept, row = _voxel_rows(points.reshape(B, -1, 3), grid)
    pix = hf * wf
    pixel = torch.div(kept, D * pix, rounding_mode="floor") * pix + kept % pix
    ctx_rows = context.permute(0, 1, 3, 4, 2).reshape(-1, C)
    values = probs.reshape(-1)[kept, None] * ctx_rows[pixel]
    flat = torch.zeros(B * X * Y * Z, C).index_add(0, row, values)
    return flat.view(B, X, Y, Z, C).permute(0, 4, 1, 2, 3).contiguous()


def _pool_inputs(case: str):
    from tacocc.grid import GridSpec
    from tacocc.ops.lss import depth_bins, frustum_points

    c = CASES[case]
    H, W = c["hf"] * 16, c["wf"] * 16
    gen = torch.Generator().manual_seed(0)
    bins = depth_bins(1.0, 1.0 + c["step"] * (c["D"] - 1), c["step"])
    points = frustum_points(camera_rig(c["N"], H, W), (c["hf"], c["wf"]), (H, W), bins)
    probs = torch.randn(1, c["N"], c["D"], c["hf"], c["wf"], generator=gen).softmax(dim=2)
    context = torch.randn(1, c["N"], c["C"], c["hf"], c["wf"], generator=gen)
    return points, probs, context, GridSpec(c["rng"], c["vox"])


def _pool_worker(args, case, method, queue):
    torch.set_num_threads(args.threads)
    from tacocc.ops.lss import voxel_pool

    points, probs, context, grid = _pool_inputs(case)
    backward = case != "small"

    def run():
        p = probs.clone().requires_grad_(backward)
        c = context.clone().requires_grad_(backward)
        if method == "ours (voxel_pool)":
            vol = voxel_pool(points, p, c, grid)[0]
        elif method == "plain autograd":
            vol = _plain_autograd(points, p, c, grid)
        else:
            vol = _naive(points, p, c, grid)
        if backward:
            (vol * vol).sum().backward()
        return vol.detach().numpy()

    t, mem, vol = measure(run, 1 if method == "naive Python loop" else args.repeat)
    kept = int(voxel_pool(points, probs, context, grid)[1].sum())
    queue.put((t, mem, vol, points[..., 0].numel(), kept))


def _branch_worker(args, mode, queue):
    torch.set_num_threads(args.threads)
    from tacocc.model.image_branch import ImageBranch, tiny_image_branch
    from tacocc.ops.lss import frustum_points, voxel_pool

    torch.manual_seed(0)
    cfg = tiny_image_branch()
    branch = ImageBranch(cfg)
    images = torch.rand(1, 6, 3, *cfg.image_size)
    M = camera_rig(6, *cfg.image_size)

    hf, wf = cfg.feature_hw
    probs = torch.rand(1, 6, branch.num_bins, hf, wf).softmax(dim=2)
    context = torch.randn(1, 6, cfg.context_channels, hf, wf)

    def run():
        if mode.startswith("of which"):
            with torch.no_grad():
                points = frustum_points(M, (hf, wf), cfg.image_size, branch.depth_bins)
                return voxel_pool(points, probs, context, cfg.grid)[0]
        if mode == "eval forward (no_grad)":
            branch.eval()
            with torch.no_grad():
                return branch(images, M).features
        branch.train()
        branch.zero_grad(set_to_none=True)
        out = branch(images, M)
        out.features.square().mean().backward()
        return out.features.detach()

    t, mem, _ = measure(run, args.repeat)
    queue.put((t, mem))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--paper", action="store_true", help="also pool at the paper's size (several GiB)")
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {args.threads} threads, CPU")
    print(
        f"{'case':<6} {'pass':<9} {'method':<20} {'points':>9} {'in grid':>9} {'time s':>9} {'peak MiB':>9} "
        f"{'speed-up':>9} {'max |diff|':>11}"
    )
    cases = ["small", "tiny"] + (["paper"] if args.paper else [])
    for case in cases:
        baseline = "naive Python loop" if case == "small" else "plain autograd"
        methods = [baseline, "ours (voxel_pool)"]
        rows = {m: in_fresh_process(_pool_worker, args, case, m) for m in methods}
        t_ref, _, v_ref, _, _ = rows[methods[0]]
        for m, (t, mem, vol, n_pts, kept) in rows.items():
            pas = "fwd" if case == "small" else "fwd+bwd"
            diff = float(np.abs(vol - v_ref).max())
            print(f"{case:<6} {pas:<9} {m:<20} {n_pts:9d} {kept:9d} {t:9.4f} {mem:9.1f} {t_ref / t:8.1f}x {diff:11.2e}")
    print()
    print(f"{'tiny ImageBranch (ResNet-18, 6 x 144 x 256, batch 1)':<52} {'time s':>9} {'peak MiB':>9}")
    for mode in ("eval forward (no_grad)", "of which frustum_points + voxel_pool", "train forward + backward"):
        t, mem = in_fresh_process(_branch_worker, args, mode)
        print(f"{mode:<52} {t:9.3f} {mem:9.1f}")


if __name__ == "__main__":
    main()
