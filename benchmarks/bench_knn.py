"""knn_voxels (grid shells) vs brute force (chunked torch.cdist + topk) on voxel sets.

    .venv/bin/python benchmarks/bench_knn.py [--n 30000] [--k 4] [--threads 2] [--repeat 3]

Each method runs in a fresh process. "peak MiB" is the growth of the process's resident set size during
one warm call (after a first call has initialised torch's kernels and thread pools) over its size just
before that call, sampled every millisecond with psutil by a background thread: the extra memory the
method needs at its high-water mark. Time is the median wall time of ``--repeat`` further runs. Both methods' squared distances are
compared (the tie order of ``topk`` on floats is unspecified, the distances are not).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics

import torch
from memory import peak_rss_mib, time_calls  # benchmarks/memory.py

GRID = (128, 128, 16)  # the paper's fused volume


def make_sets(scenario: str, n: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    X, Y, Z = GRID
    total = X * Y * Z

    def uniform(count):
        flat = torch.randperm(total, generator=gen)[:count]
        return torch.stack([torch.zeros_like(flat), flat // (Y * Z), (flat // Z) % Y, flat % Z], 1)

    if scenario == "uniform":
        return uniform(n), uniform(n)
    # clustered: targets in 40 blobs (objects, surfaces), queries spread over the grid
    centres = torch.stack([torch.randint(0, s, (40,), generator=gen) for s in GRID], 1)
    pts = centres[torch.randint(0, 40, (4 * n,), generator=gen)] + torch.randn(4 * n, 3, generator=gen) * 6
    pts = pts.round().long().clamp(min=torch.zeros(3, dtype=torch.long), max=torch.tensor(GRID) - 1)
    pts = torch.unique(pts, dim=0)
    pts = pts[torch.randperm(pts.shape[0], generator=gen)[:n]]
    target = torch.cat([torch.zeros_like(pts[:, :1]), pts], 1)
    return uniform(n), target


def bruteforce(query, target, k, chunk=1024):
    """cdist + topk over query chunks (a full 30k x 30k float matrix would be 3.6 GB)."""
    qf, tf = query[:, 1:].float(), target[:, 1:].float()
    idx, d2 = [], []
    for s in range(0, qf.shape[0], chunk):
        d = torch.cdist(qf[s : s + chunk], tf)
        v, i = torch.topk(d, k, dim=1, largest=False, sorted=True)
        idx.append(i)
        d2.append((v * v).round())
    return torch.cat(idx), torch.cat(d2)


def ours(query, target, k, method="auto"):
    from tacocc.ops.knn import knn_voxels

    return knn_voxels(query, target, k, GRID, method=method)


def _worker(args, name, scenario, queue):
    torch.set_num_threads(args.threads)
    query, target = make_sets(scenario, args.n, args.seed)
    fn = {
        "brute force (cdist+topk)": lambda: bruteforce(query, target, args.k),
        "ours, dense table": lambda: ours(query, target, args.k, "dense"),
        "ours, sorted keys": lambda: ours(query, target, args.k, "sorted"),
    }[name]
    fn()  # warm-up
    peak, (_, d2) = peak_rss_mib(fn)
    times = time_calls(fn, args.repeat)
    queue.put((statistics.median(times), peak, d2.float().numpy()))  # numpy: plain pickling


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30000, help="query and target voxels")
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    print(
        f"grid {GRID}, {args.n} query x {args.n} target voxels, k={args.k}, torch {torch.__version__}, "
        f"{args.threads} threads"
    )
    print(f"{'scenario':<10} {'method':<26} {'time s':>8} {'peak MiB':>9} {'speed-up':>9} {'same d2':>8}")
    for scenario in ("uniform", "clustered"):
        rows = {}
        for name in ("brute force (cdist+topk)", "ours, dense table", "ours, sorted keys"):
            q = ctx.Queue()
            p = ctx.Process(target=_worker, args=(args, name, scenario, q))
            p.start()
            rows[name] = q.get()
            p.join()
        t_ref, _, d2_ref = rows["brute force (cdist+topk)"]
        for name, (t, mem, d2) in rows.items():
            same = bool((d2 == d2_ref).all())
            print(f"{scenario:<10} {name:<26} {t:8.3f} {mem:9.1f} {t_ref / t:8.1f}x {str(same):>8}")


if __name__ == "__main__":
    main()
