"""The Gaussian rasterizer (tacocc.ops.rasterize) against the dense reference, and what the rendering
module adds to a training step, on CPU; optionally a rendered-vs-real picture of a synthetic frame.

    .venv/bin/python benchmarks/bench_rasterize.py [--threads 2] [--repeat 3] [--anchors 2048 8192]
        [--no-step] [--model-step] [--figure docs/images/render_vs_real.png [--cache CACHE] [--figure-iterations 100]]

Rasterizer rows: 6 cameras at 72 x 128 (the tiny preset's 144 x 256 images at the module's 1/2 scale),
``--anchors`` Gaussians on a street-like scene (ground and walls 3-40 m around the ego, 0.5 m standard
deviation: the module's initial scale on the tiny 1 m voxels; opacities 0.05-0.95), projected and
rasterized, forward + backward of a loss on the images:

  * ``dense reference``: :func:`rasterize_dense`, every pixel against every Gaussian of its camera, autograd;
  * ``tiled``: :func:`rasterize`, tile lists + chunks with the hand-written backward pass;
  * ``tiled, recompute``: the same, the chunks recomputed in the backward pass (``checkpoint=True``).

Module rows (``--no-step`` skips): ``RenderingModule`` with ``tiny_rendering()`` on a tiny-sized fused
volume (1 x 128 x 100 x 100 x 8, 15 % of the voxels non-empty, about what the tiny model's fuser gives),
40k lidar points, six 144 x 256 target images: forward + backward of the loss it returns, which is what
it adds to a training step (the rest of the backward pass is shared with L_occ). ``--model-step`` also
times a whole training step of ``TACOcc(tiny())`` on that frame (random labels) without and with the module.

Each row runs in a fresh process. Time: the best of ``--repeat`` runs after a warm-up (other jobs on a
shared machine only add to a run). "peak MiB": growth of the resident set size over its value before one
warm call, sampled every millisecond (as bench_lss.py), after handing freed pages back to the OS
(``malloc_trim``), so memory the allocator kept from the warm-up does not hide the peak. "max |diff|":
largest difference of the rendered images from the dense reference.
"""

from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from memory import in_fresh_process, peak_rss_mib, time_calls  # noqa: E402  (benchmarks/memory.py)

H, W = 72, 128
CAMERA_YAWS = (0.0, -55.0, 55.0, -110.0, 110.0, 180.0)


def camera_rig(num: int, H: int, W: int) -> torch.Tensor:
    """(num, 4, 4) lidar -> image for a ring of cameras 1.6 m up, fx = 0.79 W (as bench_lss.py)."""
    axes = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    mats = []
    for yaw in CAMERA_YAWS[:num]:
        a = np.deg2rad(yaw)
        rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = axes @ rz.T
        T[:3, 3] = -T[:3, :3] @ np.array([0.0, 0.0, 1.6])
        V = np.eye(4)
        V[:3, :3] = [[0.79 * W, 0.0, W / 2], [0.0, 0.79 * W, H / 2], [0.0, 0.0, 1.0]]
        mats.append(V @ T)
    return torch.tensor(np.stack(mats), dtype=torch.float32)


def street_gaussians(n: int, seed: int = 0):
    """n Gaussians: 60 % on the ground (z = -1.8 m in the lidar frame), the rest on walls up to 4 m."""
    g = torch.Generator().manual_seed(seed)
    r = 3 + 37 * torch.rand(n, generator=g) ** 1.5
    a = 2 * math.pi * torch.rand(n, generator=g)
    ground = torch.rand(n, generator=g) < 0.6
    z = torch.where(ground, torch.full((n,), -1.8), -1.8 + 4 * torch.rand(n, generator=g))
    means = torch.stack([r * torch.cos(a), r * torch.sin(a), z], 1)
    log_scales = torch.full((n, 3), math.log(0.5))
    quats = torch.randn(n, 4, generator=g)
    opacities = 0.05 + 0.9 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    return means, log_scales, quats, opacities, colors


def _release_freed_memory() -> None:
    """Hand the allocator's free pages back to the OS, so RSS growth measures what a call really holds."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: the peak then under-counts reused pages
        pass


def _measure(fn, repeat: int):
    fn()  # warm-up, then give the freed pages back before the peak is sampled
    _release_freed_memory()
    peak, out = peak_rss_mib(fn)
    return min(time_calls(fn, repeat)), peak, out


def _raster_worker(args, n, method, queue):
    torch.set_num_threads(args.threads)
    from tacocc.ops.gaussians import covariance_3d, project_gaussians
    from tacocc.ops.rasterize import _tile_lists, rasterize, rasterize_dense

    cams = camera_rig(6, H, W)
    base = street_gaussians(n)
    weights = torch.rand(6, H, W, 3, generator=torch.Generator().manual_seed(1))
    info = {}

    def run():
        means, log_s, quats, op, colors = [t.clone().requires_grad_(True) for t in base]
        proj = project_gaussians(means, covariance_3d(log_s.exp(), quats), op, cams, (H, W))
        args_ = (proj.means2d, proj.conics, colors, op, proj.depths, proj.radii, (H, W))
        if method == "dense reference":
            rgb, _ = rasterize_dense(*args_)
        else:
            rgb, _ = rasterize(*args_, tile_size=16, checkpoint=method == "tiled, recompute")
        (rgb * weights).sum().backward()
        if not info:
            info["visible"] = int(proj.visible.sum())
            info["pairs"] = int(_tile_lists(proj.means2d, proj.depths, proj.radii, (H, W), 16)[0].numel())
        return rgb.detach().numpy()

    t, mem, img = _measure(run, args.repeat)
    queue.put((t, mem, img, info["visible"], info["pairs"]))


def _synthetic_step_inputs(seed: int = 0):
    """Tiny-sized fused volume, lidar points and six 144 x 256 targets rendered from a street scene."""
    from tacocc.grid import GridSpec
    from tacocc.model.batch import Batch
    from tacocc.model.rendering import NUM_PARAMS, render_views

    g = torch.Generator().manual_seed(seed)
    grid = GridSpec((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (1.0, 1.0, 1.0))
    occ = torch.rand(1, *grid.shape, generator=g) < 0.15
    fused = torch.randn(1, 128, *grid.shape, generator=g) * occ[:, None]
    means, log_s, quats, op, colors = street_gaussians(8192, seed)
    theta = torch.cat([means, log_s, quats, torch.logit(op)[:, None], torch.logit(colors.clamp(0.02, 0.98))], 1)
    assert theta.shape[1] == NUM_PARAMS
    cams = camera_rig(6, 144, 256)
    with torch.no_grad():
        images = render_views(theta, cams, (144, 256))[0].clamp(0, 1)
    pts = street_gaussians(40000, seed + 1)[0]
    points = torch.cat([pts, torch.zeros(pts.shape[0], 2)], 1)
    sky = torch.zeros(1, 6, 144, 256, dtype=torch.bool)
    sky[:, :, :40] = True
    return fused, grid, Batch(images[None], cams[None], [points], sky_masks=sky)


def _step_worker(args, mode, queue):
    torch.set_num_threads(args.threads)
    from types import SimpleNamespace

    from tacocc.model.rendering import RenderingModule, tiny_rendering

    torch.manual_seed(0)
    fused, grid, batch = _synthetic_step_inputs()
    cfg = tiny_rendering(pc=mode != "L_rgb only", checkpoint=mode.endswith("recompute"))
    module = RenderingModule(cfg, 128)
    feats = fused.clone().requires_grad_(True)
    info = {}

    def run():
        res = module.run(SimpleNamespace(features=feats), batch, SimpleNamespace(grid=grid))
        loss = res.losses["pc"] if cfg.pc else res.losses["rgb_init"]
        loss.backward()
        info.update(anchors=int(res.anchors.voxels.shape[0]), rgb0=res.rgb_initial, rgb1=res.rgb_final)

    t, mem, _ = _measure(run, args.repeat)
    queue.put((t, mem, info))


def _model_worker(args, with_rendering, queue):
    """One training step (forward, training_loss, backward) of TACOcc(tiny()), with or without the module."""
    torch.set_num_threads(args.threads)
    from dataclasses import replace

    from tacocc.model.config import tiny
    from tacocc.model.objective import training_loss
    from tacocc.model.rendering import RenderingModule, tiny_rendering
    from tacocc.model.tacocc import TACOcc

    torch.manual_seed(0)
    _, _, batch = _synthetic_step_inputs()
    batch = replace(batch, labels=torch.randint(0, 17, (1, 200, 200, 16), generator=torch.Generator().manual_seed(2)))
    cfg = tiny()
    model = TACOcc(cfg).train()
    if with_rendering:
        model.rendering = RenderingModule(tiny_rendering(), cfg.fuser.out_channels)

    def run():
        model.zero_grad(set_to_none=True)
        out = model(batch)
        training_loss(out, batch, cfg.loss)["total"].backward()

    t, mem, _ = _measure(run, max(1, args.repeat - 1))
    queue.put((t, mem))


def make_figure(path: str, cache: str, iterations: int, threads: int) -> None:
    """Run the tiny model's branches and fuser (random weights) on the first validation sample of a cache,
    then the rendering module's inner loop for ``iterations`` steps; save real (top) vs rendered (bottom)."""
    import tempfile
    from dataclasses import replace
    from pathlib import Path

    from tacocc.cache.dataset import CacheDataset
    from tacocc.model.batch import collate
    from tacocc.model.config import tiny
    from tacocc.model.rendering import RenderingModule, save_render_grid, tiny_rendering
    from tacocc.model.tacocc import TACOcc, lidar_occupancy

    torch.set_num_threads(threads)
    if cache is None:
        from tacocc_prep.cli import main as prep

        root = Path(tempfile.mkdtemp(prefix="bench_rasterize_"))
        assert (
            prep(
                [
                    "synth",
                    "--out",
                    str(root / "data"),
                    "--scenes",
                    "1",
                    "--frames",
                    "2",
                    "--sweeps",
                    "3",
                    "--image-size",
                    "320x180",
                    "--seed",
                    "7",
                    "--quiet",
                ]
            )
            == 0
        )
        cache = str(root / "cache")
        assert (
            prep(
                [
                    "nuscenes",
                    "--dataroot",
                    str(root / "data" / "nuscenes"),
                    "--occ-root",
                    str(root / "data" / "occupancy"),
                    "--out",
                    cache,
                    "--quiet",
                ]
            )
            == 0
        )
    ds = CacheDataset(cache)
    batch = collate([ds[0]])
    torch.manual_seed(0)
    model = TACOcc(tiny()).eval()
    with torch.no_grad():
        image = model.image(batch.images, batch.lidar_to_image)
        lidar = model.lidar(batch.points, batch.voxels)
        fused = model.fuser(image.features, image.occupied, lidar.to_dense(), lidar_occupancy(lidar))
    cfg = replace(tiny_rendering(), iterations=iterations, max_anchors=16384)
    module = RenderingModule(cfg, model.cfg.fuser.out_channels)
    t0 = time.perf_counter()
    res = module.run(fused, batch, lidar, keep_images=True)
    print(
        f"figure: {res.anchors.voxels.shape[0]} anchors ({int(res.anchors.from_points.sum())} lidar), "
        f"{iterations} inner iterations in {time.perf_counter() - t0:.1f} s, "
        f"L_rgb {res.rgb_initial:.3f} -> {res.rgb_final:.3f}"
    )
    save_render_grid(path, res.rendered[0], res.target[0], res.valid[0])
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--anchors", type=int, nargs="*", default=[2048, 8192], help="rasterizer rows (none: skip them)")
    ap.add_argument("--no-step", action="store_true", help="skip the rendering-module rows")
    ap.add_argument(
        "--model-step", action="store_true", help="also time the tiny model's training step without and with it"
    )
    ap.add_argument("--figure", help="also write a rendered-vs-real PNG here")
    ap.add_argument("--cache", help="the cache for --figure (default: a fresh synthetic one)")
    ap.add_argument("--figure-iterations", type=int, default=100)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {args.threads} threads, CPU; 6 cameras x {H} x {W}")
    print(
        f"{'gaussians':>9} {'visible':>8} {'tile pairs':>10}  {'method':<18} {'fwd+bwd s':>10} {'peak MiB':>9} "
        f"{'speed-up':>9} {'max |diff|':>11}"
    )
    for n in args.anchors:
        methods = ["dense reference", "tiled", "tiled, recompute"]
        rows = {m: in_fresh_process(_raster_worker, args, n, m) for m in methods}
        t_ref, _, img_ref, _, _ = rows[methods[0]]
        for m, (t, mem, img, vis, pairs) in rows.items():
            diff = float(np.abs(img - img_ref).max())
            print(f"{n:9d} {vis:8d} {pairs:10d}  {m:<18} {t:10.3f} {mem:9.1f} {t_ref / t:8.1f}x {diff:11.2e}")
    if not args.no_step:
        print()
        print("RenderingModule(tiny_rendering()): forward + backward of its loss (added per training step)")
        print(f"{'mode':<26} {'anchors':>8} {'time s':>8} {'peak MiB':>9} {'L_rgb first -> final':>22}")
        for mode in ("L_rgb + L_pc (T = 3)", "L_rgb + L_pc, recompute", "L_rgb only"):
            t, mem, info = in_fresh_process(_step_worker, args, mode)
            print(f"{mode:<26} {info['anchors']:8d} {t:8.3f} {mem:9.1f} {info['rgb0']:10.4f} -> {info['rgb1']:.4f}")
    if args.model_step:
        print()
        print("TACOcc(tiny()) training step (forward + training_loss + backward, batch 1)")
        print(f"{'rendering':<26} {'time s':>8} {'peak MiB':>9}")
        base = None
        for on in (False, True):
            t, mem = in_fresh_process(_model_worker, args, on)
            base = t if base is None else base
            extra = f"  (+{t - base:.2f} s, +{100 * (t - base) / base:.0f} %)" if on else ""
            print(f"{'tiny_rendering()' if on else 'none':<26} {t:8.2f} {mem:9.1f}{extra}")
    if args.figure:
        print()
        make_figure(args.figure, args.cache, args.figure_iterations, args.threads)


if __name__ == "__main__":
    main()
