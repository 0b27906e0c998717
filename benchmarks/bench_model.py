"""Benchmark: the `tiny` model on CPU: inference latency (eval, no grad) and one training step
(forward + backward + AdamW), per stage, with 1 and 2 torch threads, on a real cache batch when given
(`--cache`), else on a synthetic batch of the same shapes.

    python benchmarks/bench_model.py [--cache CACHE] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import torch  # noqa: E402

from tacocc.model.batch import Batch, collate  # noqa: E402
from tacocc.model.config import tiny  # noqa: E402
from tacocc.model.objective import training_loss  # noqa: E402
from tacocc.model.tacocc import TACOcc, count_parameters, lidar_occupancy  # noqa: E402


def synthetic_batch(cfg) -> Batch:
    g = torch.Generator().manual_seed(0)
    H, W = cfg.image.image_size
    K = torch.tensor([[W / 2, 0, W / 2, 0], [0, W / 2, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    mats = []
    for yaw in torch.arange(6) * (torch.pi / 3):
        c, s = torch.cos(yaw), torch.sin(yaw)
        # lidar (x right, y forward, z up) -> camera (x right, y down, z forward), turned by yaw
        R = torch.tensor([[c, -s, 0], [0, 0, -1], [s, c, 0]], dtype=torch.float32)
        T = torch.eye(4)
        T[:3, :3] = R
        mats.append(K @ T)
    pts = torch.rand(150_000, 5, generator=g) * torch.tensor([100, 100, 6, 255, 0.5]) - torch.tensor([50, 50, 4, 0, 0])
    labels = torch.randint(0, 17, (1, 200, 200, 16), generator=g)
    return Batch(torch.rand(1, 6, 3, H, W, generator=g), torch.stack(mats)[None], [pts], labels)


def timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    cfg = tiny()
    torch.manual_seed(0)
    model = TACOcc(cfg)
    if args.cache:
        from tacocc.cache.dataset import CacheDataset

        batch = collate([CacheDataset(args.cache, split="train")[0]])
        source = f"cache {args.cache}"
    else:
        batch = synthetic_batch(cfg)
        source = "synthetic batch"
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    print(f"\ntiny preset, {count_parameters(model):,} parameters, {source}, batch 1, {os.cpu_count()} cpus")
    print(f"{'threads':>8} {'image':>8} {'lidar':>8} {'fuser':>8} {'head':>8} {'infer s':>8} {'train step s':>13}")
    for threads in args.threads:
        torch.set_num_threads(threads)
        model.eval()
        with torch.no_grad():
            model(batch)  # warm-up
            t_img = timed(lambda: model.image(batch.images, batch.lidar_to_image), args.repeats)
            img = model.image(batch.images, batch.lidar_to_image)
            t_lid = timed(lambda: model.lidar(batch.points), args.repeats)
            lid = model.lidar(batch.points)
            dense, occ = lid.to_dense(), lidar_occupancy(lid)
            t_fus = timed(lambda: model.fuser(img.features, img.occupied, dense, occ), args.repeats)
            fused = model.fuser(img.features, img.occupied, dense, occ)
            t_head = timed(lambda: model.head(fused.features), args.repeats)
            t_inf = timed(lambda: model(batch), args.repeats)
        model.train()

        def step():
            out = model(batch)
            loss = training_loss(out, batch, cfg.loss)["total"]
            opt.zero_grad()
            loss.backward()
            opt.step()

        step()
        t_train = timed(step, args.repeats)
        print(f"{threads:>8} {t_img:>8.2f} {t_lid:>8.2f} {t_fus:>8.2f} {t_head:>8.2f} {t_inf:>8.2f} {t_train:>13.2f}")


if __name__ == "__main__":
    main()
