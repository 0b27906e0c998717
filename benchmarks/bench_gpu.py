"""One CUDA check of the whole project, for a bare GPU machine (torch with CUDA, numpy, pandas, pyarrow,
opencv, matplotlib, scipy, tqdm, pytest; no nuscenes-devkit, no open3d, no network).

    PYTHONPATH=. python benchmarks/bench_gpu.py [--cache data/gpu_cache] [--out data/gpu_check]   # or: make gpu-check
    python benchmarks/bench_gpu.py --dry-run [--cache CACHE]   # the same code on the CPU at tiny sizes (CI)

Stages, each reported as a row (and all of them in ``OUT/report.json`` and ``OUT/report.md``):

1. ``environment``: Python, torch, CUDA, the card, numpy; whether gsplat and spconv import.
2. ``tests``: the test files that need no synthetic world (no open3d or devkit there), under pytest; among
   them the CUDA comparisons against gsplat and spconv, which run where those are installed.
3. ``op:...``: each of our operators on the device against its CPU reference on the same inputs: grid
   kNN (exact), dynamic voxelization, submanifold and strided sparse conv, LSS pooling and the tile
   rasterizer (forward and gradients, float32 on the device against float64 on the CPU); spconv and
   gsplat against ours on the device when they import.
4. ``train``: a few steps of the ``paper`` preset (with the rendering module) in bf16 autocast through
   ``tacocc.train.loop.train`` on ``--cache`` (a small paper-size cache, ``make gpu-cache`` here), or,
   with no cache, on a fabricated paper-size batch through the same model, loss and optimiser: seconds
   per step, the loss, peak memory.
5. ``infer``: per-keyframe inference latency and peak memory (``tacocc.train.predict`` on the cache's val
   split, fp32; and under bf16 autocast), beside the paper's 0.64 s and 11.78 GB on an RTX A6000.

``--dry-run`` runs every stage on the CPU: the tests stage on one small test file, the operators at small
sizes, ``tiny`` instead of ``paper`` (fp32: tacocc-train uses autocast on CUDA only), so CI keeps this
script working where no GPU is. ``--budget-s`` stops starting new stages once that much time has passed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # as PYTHONPATH=. does
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from checkouts import tree_import_path  # noqa: E402

try:  # installed (pip install --no-deps -e .): the folders import under their installed names already
    import tacocc_eval  # noqa: F401
    import tacocc_prep  # noqa: F401

    IMPORT_PATH = str(ROOT)
except ImportError:  # used through PYTHONPATH=.: links named as the installed packages
    IMPORT_PATH = tree_import_path(ROOT, Path(tempfile.mkdtemp(prefix="tacocc-links-")))
    sys.path[:0] = IMPORT_PATH.split(os.pathsep)

import torch  # noqa: E402

PAPER = {"latency_s": 0.64, "memory_gb": 11.78, "card": "RTX A6000"}
# test modules that build a synthetic world (open3d, nuscenes-devkit) through these fixtures
WORLD_FIXTURES = ("synth_dir", "synth_cache", "nusc", "keyframe_tokens", "kitti_world", "kitti_cache", "kitti_root")


class Report:
    def __init__(self) -> None:
        self.rows: List[Dict[str, object]] = []
        self.start = time.perf_counter()

    def add(self, stage: str, ok: bool, summary: str, **details) -> None:
        row = {"stage": stage, "ok": bool(ok), "summary": summary, **details}
        self.rows.append(row)
        print(f"[{'ok' if ok else 'FAIL'}] {stage}: {summary}", flush=True)

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def markdown(self) -> str:
        lines = ["| stage | ok | result |", "|---|---|---|"]
        lines += [f"| {r['stage']} | {'yes' if r['ok'] else '**no**'} | {r['summary']} |" for r in self.rows]
        return "\n".join(lines)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn: Callable, device: torch.device):
    _sync(device)
    t = time.perf_counter()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - t


# --- 1. environment ------------------------------------------------------------------------------------
def stage_environment(rep: Report, device: torch.device) -> None:
    import numpy as np

    from tacocc.ops.gsplat_backend import gsplat_unavailable_reason
    from tacocc.ops.spconv_backend import spconv_unavailable_reason

    card = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    info = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "device": str(device),
        "card": card,
        "numpy": np.__version__,
        "gsplat": gsplat_unavailable_reason() or "available",
        "spconv": spconv_unavailable_reason() or "available",
    }
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info["memory_gb"] = round(props.total_memory / 1e9, 1)
        info["capability"] = f"{props.major}.{props.minor}"
    rep.add(
        "environment",
        True,
        f"{card}, torch {torch.__version__} (CUDA {torch.version.cuda}), Python "
        f"{info['python']}, numpy {info['numpy']}; gsplat: {info['gsplat']}; spconv: {info['spconv']}",
        **info,
    )


# --- 2. tests ------------------------------------------------------------------------------------------
def world_free_test_files() -> List[Path]:
    """Test files of ``tests/tacocc`` that use none of the synthetic-world fixtures."""
    files = []
    for path in sorted((ROOT / "tests" / "tacocc").rglob("test_*.py")):
        text = path.read_text()
        if not any(f"{name})" in text or f"{name}," in text or f"{name}:" in text for name in WORLD_FIXTURES):
            files.append(path)
    return files


def stage_tests(rep: Report, dry_run: bool, timeout: float) -> None:
    files = [ROOT / "tests" / "tacocc" / "ops" / "test_ssim.py"] if dry_run else world_free_test_files()
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs", *map(str, files)]
    env = dict(os.environ, PYTHONPATH=IMPORT_PATH + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t = time.perf_counter()
    try:
        res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        tail = [ln for ln in res.stdout.strip().splitlines() if ln.strip()][-1:] or ["no output"]
        skips = [ln for ln in res.stdout.splitlines() if ln.startswith("SKIPPED")]
        ok = res.returncode == 0
        detail = res.stdout[-4000:] if not ok else ""
    except subprocess.TimeoutExpired:
        tail, skips, ok, detail = [f"timed out after {timeout:.0f} s"], [], False, ""
    rep.add(
        "tests", ok, f"{len(files)} files: {tail[0]} ({time.perf_counter() - t:.0f} s)", skipped=skips, output=detail
    )


# --- 3. operators --------------------------------------------------------------------------------------
def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b| (0 for two empty or all-zero tensors)."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    scale = float(b.abs().max()) if b.numel() else 0.0
    return float((a - b).abs().max()) / scale if scale > 0 else float((a - b).abs().max()) if a.numel() else 0.0


def _leaf(t: torch.Tensor, device, dtype) -> torch.Tensor:
    """A fresh leaf copy that requires a gradient (``.to`` alone may return ``t`` itself)."""
    return t.detach().to(device=device, dtype=dtype).clone().requires_grad_(True)


def _random_voxels(n: int, shape, batch: int, gen: torch.Generator) -> torch.Tensor:
    total = batch * shape[0] * shape[1] * shape[2]
    flat = torch.randperm(total, generator=gen)[:n]
    X, Y, Z = shape
    return torch.stack([flat // (X * Y * Z), (flat // (Y * Z)) % X, (flat // Z) % Y, flat % Z], 1)


def op_knn(device, small):
    from tacocc.ops.knn import knn_voxels

    gen = torch.Generator().manual_seed(0)
    shape = (32, 32, 8) if small else (128, 128, 16)
    q = _random_voxels(2000 if small else 30000, shape, 2, gen)
    t = _random_voxels(300 if small else 5000, shape, 2, gen)
    (ref_i, ref_d), cpu_s = _timed(lambda: knn_voxels(q, t, 4, shape, batch_size=2), torch.device("cpu"))
    (idx, d2), dev_s = _timed(lambda: knn_voxels(q.to(device), t.to(device), 4, shape, batch_size=2), device)
    ok = torch.equal(idx.cpu(), ref_i) and torch.equal(d2.cpu(), ref_d)
    return {
        "ok": ok,
        "diff": 0.0 if ok else 1.0,
        "tol": 0.0,
        "cpu_s": cpu_s,
        "dev_s": dev_s,
        "what": f"{q.shape[0]} queries x {t.shape[0]} targets on {shape}, k=4: indices and distances equal",
    }


def op_voxelize(device, small):
    from tacocc.grid import GridSpec
    from tacocc.ops.voxelize import dynamic_voxelize

    gen = torch.Generator().manual_seed(1)
    n = 20000 if small else 300000
    pts = torch.rand(n, 5, generator=gen) * torch.tensor([100, 100, 8, 255, 0.5]) - torch.tensor([50, 50, 5, 0, 0])
    grid = GridSpec(
        (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.5, 0.5, 0.5) if small else (100 / 1024, 100 / 1024, 0.125)
    )
    (rc, rf, rp), cpu_s = _timed(lambda: dynamic_voxelize([pts.double()], grid), torch.device("cpu"))
    (c, f, p), dev_s = _timed(lambda: dynamic_voxelize([pts.to(device)], grid), device)
    same_sites = torch.equal(c.cpu(), rc) and torch.equal(p.cpu(), rp)
    diff = _rel(f, rf) if same_sites else 1.0
    return {
        "ok": same_sites and diff < 1e-5,
        "diff": diff,
        "tol": 1e-5,
        "cpu_s": cpu_s,
        "dev_s": dev_s,
        "what": f"{n} points, {rc.shape[0]} voxels: sites equal, features (float32 vs float64)",
    }


def _sparse_case(device, small, dtype):
    from tacocc.ops.sparse_conv import SparseVoxelTensor

    gen = torch.Generator().manual_seed(2)
    shape = (64, 64, 16) if small else (256, 256, 32)
    coords = _random_voxels(3000 if small else 40000, shape, 2, gen)
    coords = coords[
        torch.argsort(((coords[:, 0] * shape[0] + coords[:, 1]) * shape[1] + coords[:, 2]) * shape[2] + coords[:, 3])
    ]
    feats = torch.randn(coords.shape[0], 16, generator=gen, dtype=torch.float64)
    x = SparseVoxelTensor(_leaf(feats, device, dtype), coords.to(device), shape, 2)
    return x, gen


def op_sparse_conv(device, small):
    from tacocc.ops.sparse_conv import SparseConv3d, SubMConv3d

    rows = []
    for name, make in (
        ("subm", lambda: SubMConv3d(16, 32, 3)),
        ("strided", lambda: SparseConv3d(16, 32, 3, stride=2, padding=1)),
    ):
        torch.manual_seed(3)
        conv = make()
        results = {}
        for key, dev, dtype in (("cpu", torch.device("cpu"), torch.float64), ("dev", device, torch.float32)):
            x, gen = _sparse_case(dev, small, dtype)
            layer = make().to(device=dev, dtype=dtype)
            layer.load_state_dict(conv.state_dict())
            out, s = _timed(lambda: layer(x), dev)
            g = torch.randn(out.features.shape, generator=gen, dtype=torch.float64).to(device=dev, dtype=dtype)
            (out.features * g).sum().backward()
            results[key] = (out, x.features.grad, layer.weight.grad, s)
        ref, got = results["cpu"], results["dev"]
        diff = max(_rel(got[0].features, ref[0].features), _rel(got[1], ref[1]), _rel(got[2], ref[2]))
        same = torch.equal(got[0].coords.cpu(), ref[0].coords)
        rows.append((name, same and diff < 1e-4, diff, ref[3], got[3], ref[0].features.shape[0]))
    return {
        "ok": all(r[1] for r in rows),
        "diff": max(r[2] for r in rows),
        "tol": 1e-4,
        "cpu_s": sum(r[3] for r in rows),
        "dev_s": sum(r[4] for r in rows),
        "what": ", ".join(f"{r[0]} ({r[5]} sites)" for r in rows) + ": sites equal, outputs and gradients",
    }


def op_lss(device, small):
    from tacocc.grid import GridSpec
    from tacocc.ops.lss import depth_bins, frustum_points, voxel_pool

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_lss import camera_rig

    gen = torch.Generator().manual_seed(4)
    H, W, hf, wf, D, C = (144, 256, 9, 16, 20, 16) if small else (896, 1600, 28, 50, 59, 64)
    grid = GridSpec((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (1.0, 1.0, 1.0) if small else (100 / 128, 100 / 128, 0.5))
    bins = depth_bins(1.0, 1.0 + D - 1, 1.0)
    cams = camera_rig(6, H, W)
    probs = torch.rand(1, 6, D, hf, wf, generator=gen, dtype=torch.float64).softmax(2)
    ctx = torch.randn(1, 6, C, hf, wf, generator=gen, dtype=torch.float64)
    # the same float32 frustum points on both sides: a point on a voxel boundary must fall on one side of it
    points = frustum_points(cams.double(), (hf, wf), (H, W), bins).float()
    g = torch.randn(1, C, *grid.shape, generator=gen, dtype=torch.float64)
    res = {}
    for key, dev in (("cpu", torch.device("cpu")), ("dev", device)):
        p, c = _leaf(probs, dev, torch.float32), _leaf(ctx, dev, torch.float32)
        (vol, hits), s = _timed(lambda: voxel_pool(points.to(dev), p, c, grid), dev)
        (vol * g.to(device=dev, dtype=torch.float32)).sum().backward()
        res[key] = (vol, hits, p.grad, c.grad, s)
    ref, got = res["cpu"], res["dev"]
    diff = max(_rel(got[0], ref[0]), _rel(got[2], ref[2]), _rel(got[3], ref[3]))
    ok = torch.equal(got[1].cpu(), ref[1]) and diff < 1e-5
    return {
        "ok": ok,
        "diff": diff,
        "tol": 1e-5,
        "cpu_s": ref[4],
        "dev_s": got[4],
        "what": f"6 x {D} x {hf} x {wf} frustum points, C={C}, {grid.shape}, float32 on both: hits equal, volume "
        "and gradients (sums in another order)",
    }


def _gaussian_case(n, H, W, gen):
    from tacocc.ops.gaussians import covariance_3d, project_gaussians

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_lss import camera_rig

    r = 3 + 30 * torch.rand(n, generator=gen, dtype=torch.float64)
    a = 2 * math.pi * torch.rand(n, generator=gen, dtype=torch.float64)
    means = torch.stack(
        [r * torch.cos(a), r * torch.sin(a), -1.5 + 3 * torch.rand(n, generator=gen, dtype=torch.float64)], 1
    )
    scales = 0.2 + 0.5 * torch.rand(n, 3, generator=gen, dtype=torch.float64)
    quats = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    opac = 0.05 + 0.9 * torch.rand(n, generator=gen, dtype=torch.float64)
    colors = torch.rand(n, 3, generator=gen, dtype=torch.float64)
    cams = camera_rig(6, H, W).double()[0]
    proj = project_gaussians(means, covariance_3d(scales, quats), opac, cams, (H, W), near=0.2)
    return proj, colors, opac


def op_rasterize(device, small):
    from tacocc.ops.rasterize import rasterize

    gen = torch.Generator().manual_seed(5)
    n, H, W = (500, 56, 100) if small else (20000, 224, 400)
    proj, colors, opac = _gaussian_case(n, H, W, gen)
    g = torch.rand(6, H, W, 3, generator=gen, dtype=torch.float64)
    res = {}
    for key, dev, dtype in (("cpu", torch.device("cpu"), torch.float64), ("dev", device, torch.float32)):
        m2, con = _leaf(proj.means2d, dev, dtype), _leaf(proj.conics, dev, dtype)
        col, op = _leaf(colors, dev, dtype), _leaf(opac, dev, dtype)
        (rgb, alpha), s = _timed(
            lambda: rasterize(m2, con, col, op, proj.depths.to(device=dev, dtype=dtype), proj.radii.to(dev), (H, W)),
            dev,
        )
        (rgb * g.to(device=dev, dtype=dtype)).sum().backward()
        res[key] = (
            rgb,
            alpha,
            m2.grad,
            con.grad,
            col.grad,
            op.grad,
            s,
            (m2, con, col, op, proj.depths.to(device=dev, dtype=dtype), proj.radii.to(dev)),
        )
    ref, got = res["cpu"], res["dev"]
    # float32 on the device against float64: the compositing of a few hundred layers per pixel
    diff = max(_rel(got[i], ref[i]) for i in range(6))
    out = {
        "ok": diff < 2e-3,
        "diff": diff,
        "tol": 2e-3,
        "cpu_s": ref[6],
        "dev_s": got[6],
        "what": f"{n} Gaussians, 6 views of {W}x{H}: image, alpha and gradients (means, conics, colours, opacities)",
    }
    from tacocc.ops.gsplat_backend import gsplat_unavailable_reason

    if device.type == "cuda" and gsplat_unavailable_reason() is None:
        from tacocc.ops.gsplat_backend import rasterize_gsplat

        args = [t.detach() for t in got[7][:4]] + [got[7][4], got[7][5]]
        (grgb, galpha), gs = _timed(lambda: rasterize_gsplat(*args, (H, W)), device)
        out["gsplat"] = {"diff": max(_rel(grgb, got[0]), _rel(galpha, got[1])), "dev_s": gs}
        out["ok"] = out["ok"] and out["gsplat"]["diff"] < 1e-3
        out["what"] += f"; gsplat against ours: {out['gsplat']['diff']:.1e}"
    return out


def op_spconv(device, small):
    from tacocc.ops.spconv_backend import spconv_unavailable_reason

    reason = spconv_unavailable_reason() if device.type == "cuda" else "the dry run is on the CPU"
    if reason is not None:
        return {
            "ok": True,
            "diff": 0.0,
            "tol": 0.0,
            "cpu_s": 0.0,
            "dev_s": 0.0,
            "what": f"not run: {reason}",
            "skipped": True,
        }
    from tacocc.ops.sparse_conv import SubMConv3d

    torch.manual_seed(6)
    ours, theirs = SubMConv3d(16, 32, 3).to(device), SubMConv3d(16, 32, 3, backend="spconv").to(device)
    theirs.load_state_dict(ours.state_dict())
    x, _ = _sparse_case(device, small, torch.float32)
    a, sa = _timed(lambda: ours(x), device)
    b, sb = _timed(lambda: theirs(x), device)
    diff = _rel(b.features, a.features)
    return {
        "ok": diff < 1e-4,
        "diff": diff,
        "tol": 1e-4,
        "cpu_s": sa,
        "dev_s": sb,
        "what": "spconv's SubMConv3d against ours on the device (the cpu_s column holds ours)",
    }


OPS = {
    "knn": op_knn,
    "voxelize": op_voxelize,
    "sparse_conv": op_sparse_conv,
    "lss_pool": op_lss,
    "rasterize": op_rasterize,
    "spconv": op_spconv,
}


def stage_operators(rep: Report, device: torch.device, small: bool) -> None:
    for name, fn in OPS.items():
        try:
            r = fn(device, small)
        except Exception as exc:  # noqa: BLE001 - a failing operator is a row, not the end of the check
            rep.add(f"op:{name}", False, f"{type(exc).__name__}: {exc}")
            continue
        ok = r.pop("ok")
        speed = "" if r.get("skipped") else f"; CPU {r['cpu_s'] * 1e3:.0f} ms, {device.type} {r['dev_s'] * 1e3:.0f} ms"
        rep.add(f"op:{name}", ok, f"{r['what']}: max rel. diff {r['diff']:.1e} (tol {r['tol']:.0e}){speed}", **r)


# --- 4, 5. training and inference ----------------------------------------------------------------------
def fabricated_batch(cfg, seed: int = 0):
    """A paper-size stand-in for a cache sample when none is given: six cameras in a ring, a ground plane
    and boxes seen by a 32-beam lidar over 10 sweeps (about 300k points), labels from the same boxes."""
    from tacocc.model.batch import Batch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_lss import camera_rig

    gen = torch.Generator().manual_seed(seed)
    H, W = cfg.image.image_size
    images = torch.rand(1, 6, 3, H // 8, W // 8, generator=gen)
    images = torch.nn.functional.interpolate(images[0], size=(H, W), mode="bilinear", align_corners=False)[None]
    az = torch.rand(300_000, generator=gen) * 2 * math.pi
    elev = torch.deg2rad(-30.67 + 41.33 * torch.rand(300_000, generator=gen))
    r = torch.where(elev < 0, (1.84 / torch.tan(-elev)).clamp(max=60.0), 20 + 30 * torch.rand(300_000, generator=gen))
    xyz = torch.stack(
        [r * torch.cos(az) * torch.cos(elev), r * torch.sin(az) * torch.cos(elev), 1.84 + r * torch.sin(elev) - 1.84], 1
    )
    pts = torch.cat([xyz, 255 * torch.rand(300_000, 1, generator=gen), 0.45 * torch.rand(300_000, 1, generator=gen)], 1)
    X, Y, Z = cfg.head.label_shape
    labels = torch.zeros(1, X, Y, Z, dtype=torch.long)
    labels[0, :, :, Z // 2 - 2] = 11  # the road at z about -1.8 m
    for _ in range(40):
        i, j = (int(v) for v in torch.randint(0, X - 10, (2,), generator=gen))
        labels[0, i : i + 9, j : j + 4, Z // 2 - 1 : Z // 2 + 2] = int(torch.randint(1, 11, (1,), generator=gen))
    sky = torch.zeros(1, 6, H, W, dtype=torch.bool)
    sky[:, :, : H // 3] = True
    return Batch(images, camera_rig(6, H, W), [pts], labels, sky, ["fabricated"], ["large"])


def _peak(device) -> Dict[str, float]:
    if device.type != "cuda":
        import resource

        return {"peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, "kind": "process peak RSS"}
    return {
        "peak_gb": torch.cuda.max_memory_allocated(device) / 1e9,
        "reserved_gb": torch.cuda.max_memory_reserved(device) / 1e9,
        "kind": "CUDA peak allocated",
    }


def stage_training(
    rep: Report, device: torch.device, cfg, cache: Optional[Path], out: Path, steps: int
) -> Optional[Path]:
    from tacocc.train.config import TrainConfig

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    # one CPU thread in the dry run: two fight over a shared CI machine's cores
    tc = TrainConfig(
        steps=steps,
        lr=1e-4,
        warmup_steps=1,
        amp=True,
        log_every=1,
        checkpoint_every=steps,
        threads=1 if device.type == "cpu" else 0,
        tensorboard="off",
    )
    bf16 = "bf16 autocast" if device.type == "cuda" else "fp32 (autocast is CUDA-only in tacocc-train)"
    if cache is not None:
        from tacocc.train.loop import train

        run = out / "run"
        if run.exists():
            import shutil

            shutil.rmtree(run)
        t = time.perf_counter()
        rows = train(cfg, tc, cache, run, device=device, show_progress=False)
        total = time.perf_counter() - t
        per_step = [1.0 / r["samples_per_s"] for r in rows]
        losses = [r["loss"] for r in rows]
        timing = json.loads((run / "timing.json").read_text())
        peak = _peak(device)
        ok = len(rows) == steps and all(math.isfinite(v) for v in losses)
        rep.add(
            "train",
            ok,
            f"{cfg.name}, {steps} steps on {cache.name} in {bf16}: {statistics.median(per_step[1:] or per_step):.2f} "
            f"s/step after the first ({per_step[0]:.1f} s), loss {losses[0]:.2f} -> {losses[-1]:.2f}, peak "
            f"{peak['peak_gb']:.2f} GB ({peak['kind']}); {total:.0f} s with model build and checkpoint",
            losses=losses,
            seconds_per_step=per_step,
            timing=timing,
            **peak,
        )
        return run
    # no cache: the same model, objective and optimiser on a fabricated batch
    from tacocc.model.objective import training_loss
    from tacocc.model.tacocc import TACOcc
    from tacocc.train.loop import _autocast, build_optimizer

    torch.manual_seed(0)
    model = TACOcc(cfg).to(device).train()
    opt, _ = build_optimizer(model, tc)
    batch = fabricated_batch(cfg).to(device)
    losses, per_step = [], []
    for _ in range(steps):

        def step():
            with _autocast(device, True):
                loss = training_loss(model(batch), batch, cfg.loss)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            return float(loss.detach())

        loss, s = _timed(step, device)
        losses.append(loss)
        per_step.append(s)
    peak = _peak(device)
    ok = all(math.isfinite(v) for v in losses)
    rep.add(
        "train",
        ok,
        f"{cfg.name}, {steps} steps on a fabricated batch in {bf16}: {statistics.median(per_step[1:] or per_step):.2f} "
        f"s/step after the first, loss {losses[0]:.2f} -> {losses[-1]:.2f}, peak {peak['peak_gb']:.2f} GB ({peak['kind']})",
        losses=losses,
        seconds_per_step=per_step,
        **peak,
    )
    return None


def stage_inference(
    rep: Report, device: torch.device, cfg, cache: Optional[Path], run: Optional[Path], out: Path, repeats: int
) -> None:
    from tacocc.model.tacocc import TACOcc

    paper = f"paper: {PAPER['latency_s']} s, {PAPER['memory_gb']} GB on an {PAPER['card']}"
    if run is not None and cache is not None:
        from tacocc.grid import GridSpec
        from tacocc.predictions import read_prediction
        from tacocc.train.predict import predict

        pred = out / "pred"
        n = predict(run, cache, pred, split="val", device=device, show_progress=False)
        grid = GridSpec(tuple(cfg.pc_range), tuple(cfg.label_voxel))
        preds = [read_prediction(p, grid, cfg.head.num_classes) for p in sorted(pred.glob("*.npz"))]
        lat = [p.latency_ms / 1e3 for p in preds]
        mem = [p.peak_memory_mb * 2**20 / 1e9 for p in preds]
        kind = "CUDA peak allocated" if device.type == "cuda" else "process peak RSS"
        rep.add(
            "infer fp32",
            n > 0,
            f"{n} val keyframes through tacocc-predict: median {statistics.median(lat):.3f} s per keyframe, "
            f"peak {max(mem):.2f} GB ({kind}); {paper}",
            latency_s=lat,
            peak_gb=max(mem),
        )
        from tacocc.cache.dataset import CacheDataset
        from tacocc.model.batch import collate
        from tacocc.train.checkpoint import latest_checkpoint, load_checkpoint

        model = TACOcc(cfg).to(device)
        model.load_state_dict(load_checkpoint(latest_checkpoint(run))["model"])
        batch = collate([CacheDataset(cache, split="val")[0]]).to(device)
    else:
        torch.manual_seed(0)
        model = TACOcc(cfg).to(device)
        batch = fabricated_batch(cfg, seed=1).to(device)
    if device.type == "cpu":
        torch.set_num_threads(1)
    model.eval()
    # bf16 on the CPU runs on slow reference kernels (no bf16 convolutions here): the dry run times fp32 only
    precisions = (() if run is not None and cache is not None else ("fp32",)) + (
        ("bf16",) if device.type == "cuda" else ()
    )
    for precision in precisions:

        def ctx():
            if precision == "bf16":
                return torch.autocast(device.type, dtype=torch.bfloat16)
            return torch.autocast(device.type, enabled=False)

        with torch.no_grad():
            with ctx():
                model(batch)  # warm-up
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            times = []
            for _ in range(repeats):
                with ctx():
                    _, s = _timed(lambda: model(batch), device)
                times.append(s)
        peak = _peak(device)
        rep.add(
            f"infer {precision}",
            True,
            f"median {statistics.median(times):.3f} s per keyframe over {repeats}, peak "
            f"{peak['peak_gb']:.2f} GB ({peak['kind']}); {paper}",
            latency_s=times,
            **peak,
        )


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="a cache built for --config (default: data/gpu_cache when it exists and this is not a dry run)",
    )
    ap.add_argument("--config", default=None, help="model preset (default: paper; tiny with --dry-run)")
    ap.add_argument("--out", type=Path, default=ROOT / "data" / "gpu_check", help="report.json, report.md, the run")
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: 4; 2 with --dry-run)")
    ap.add_argument("--repeats", type=int, default=None, help="inference repeats (default: 5; 1 with --dry-run)")
    ap.add_argument("--dry-run", action="store_true", help="every stage on the CPU at small sizes")
    ap.add_argument(
        "--skip", nargs="*", default=[], choices=("tests", "ops", "train", "infer"), help="stages to leave out"
    )
    ap.add_argument("--budget-s", type=float, default=450.0, help="start no new stage after this many seconds")
    args = ap.parse_args(argv)

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if not args.dry_run and not torch.cuda.is_available():
        print("bench_gpu: no CUDA device here; --dry-run runs the same stages on the CPU", file=sys.stderr)
        return 2
    device = torch.device("cpu") if args.dry_run else torch.device("cuda", torch.cuda.current_device())
    name = args.config or ("tiny" if args.dry_run else "paper")
    from tacocc.model.config import config_by_name

    cfg = config_by_name(name)
    steps = args.steps or (2 if args.dry_run else 4)
    repeats = args.repeats or (1 if args.dry_run else 5)
    cache = args.cache
    if cache is None and not args.dry_run and (ROOT / "data" / "gpu_cache" / "manifest.json").is_file():
        cache = ROOT / "data" / "gpu_cache"
    args.out.mkdir(parents=True, exist_ok=True)
    rep = Report()
    stages = [("env", lambda: stage_environment(rep, device))]
    if "tests" not in args.skip:
        stages.append(("tests", lambda: stage_tests(rep, args.dry_run, timeout=max(60.0, args.budget_s / 2))))
    if "ops" not in args.skip:
        stages.append(("ops", lambda: stage_operators(rep, device, small=args.dry_run)))
    holder: Dict[str, Optional[Path]] = {"run": None}
    if "train" not in args.skip:
        stages.append(("train", lambda: holder.update(run=stage_training(rep, device, cfg, cache, args.out, steps))))
    if "infer" not in args.skip:
        stages.append(("infer", lambda: stage_inference(rep, device, cfg, cache, holder["run"], args.out, repeats)))
    for stage, fn in stages:
        if rep.elapsed() > args.budget_s:
            rep.add(stage, False, f"not started: {rep.elapsed():.0f} s spent, over --budget-s {args.budget_s:.0f}")
            continue
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - report and go on: one broken stage must not hide the others
            import traceback

            rep.add(stage, False, f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc()[-3000:])
    total = rep.elapsed()
    ok = all(r["ok"] for r in rep.rows)
    text = (
        f"bench_gpu on {rep.rows[0].get('card', device)} ({'dry run, CPU' if args.dry_run else 'CUDA'}), "
        f"{name}, {total:.0f} s\n\n{rep.markdown()}\n"
    )
    print("\n" + text)
    (args.out / "report.md").write_text(text)
    (args.out / "report.json").write_text(
        json.dumps(
            {"ok": ok, "seconds": total, "config": name, "dry_run": args.dry_run, "rows": rep.rows},
            indent=1,
            default=str,
        )
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
