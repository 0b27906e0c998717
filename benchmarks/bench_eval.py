"""Evaluation throughput: samples/s of tacocc-eval's full metric path on N random 200 x 200 x 16
label/prediction pairs, against the floor of just loading the same files.

    .venv/bin/python benchmarks/bench_eval.py [--samples 50] [--repeats 3]

Rows (each the median of ``--repeats`` passes over warm files):
  load files (floor)   np.load of every label .npy and of every array in every prediction .npz
  load + validate      tacocc.occupancy.load_occupancy (sparse -> dense) + tacocc.predictions.read_prediction
  eval, no ranges      tacocc_eval.evaluate.evaluate through the nuScenes label source, whole grid only
  eval, 3 ranges       the same with --ranges 25 50 100 (square): the default
  eval, 3 ranges + k   the same with a k histogram in every file (k-frequency, 'objects' rule)
The last column is tracemalloc's peak during one pass: it should not grow with --samples.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tacocc.grid import nuscenes_occ_grid  # noqa: E402
from tacocc.occupancy import label_path, load_occupancy, save_occupancy  # noqa: E402
from tacocc.predictions import prediction_path, read_prediction, write_prediction  # noqa: E402
from tacocc_eval.evaluate import EvalConfig, evaluate  # noqa: E402
from tacocc_eval.labels import NuScenesOccLabels  # noqa: E402
from tacocc_eval.runs import PredictionRun  # noqa: E402

VERSION = "v1.0-bench"


def make_world(root: Path, n: int, with_k: bool, seed: int = 0):
    """n keyframes in one scene: labels ~8 % occupied, 1 % ignore; predictions = labels with 3 % of the
    voxels replaced at random (random noise compresses worse than a real prediction: a pessimistic load)."""
    grid = nuscenes_occ_grid()
    rng = np.random.default_rng(seed)
    tables = root / "nuscenes" / VERSION
    tables.mkdir(parents=True)
    samples, sample_data = [], []
    for i in range(n):
        token, lidar = f"{i:032x}", f"bench__LIDAR_TOP__{1_000_000 + i}.pcd.bin"
        samples.append({"token": token, "scene_token": "s0", "timestamp": 1_000_000 + i})
        sample_data.append(
            {"token": f"sd{i}", "sample_token": token, "is_key_frame": True, "filename": f"samples/LIDAR_TOP/{lidar}"}
        )
        u = rng.random(grid.shape)
        gt = np.zeros(grid.shape, np.uint8)
        occ = u < 0.08
        gt[occ] = rng.integers(1, 17, int(occ.sum()), dtype=np.uint8)
        gt[(u >= 0.08) & (u < 0.09)] = 255
        save_occupancy(label_path(root / "occ", lidar), gt)
        pred = np.where(gt == 255, 0, gt).astype(np.uint8)
        flip = rng.random(grid.shape) < 0.03
        pred[flip] = rng.integers(0, 17, int(flip.sum()), dtype=np.uint8)
        k = {1: 30000, 2: 40000, 3: 20000, 4: 10000} if with_k else None
        write_prediction(root / "pred", token, pred, k, latency_ms=500.0, peak_mem_mb=11000.0, num_classes=17)
    (tables / "scene.json").write_text(json.dumps([{"token": "s0", "name": "scene-bench"}]))
    (tables / "sample.json").write_text(json.dumps(samples))
    (tables / "sample_data.json").write_text(json.dumps(sample_data))
    return NuScenesOccLabels(root / "occ", root / "nuscenes", VERSION, "all", grid), PredictionRun(
        "bench", root / "pred"
    )


def timed(fn, repeats: int):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return statistics.median(times), peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    grid = nuscenes_occ_grid()
    rows = []
    with tempfile.TemporaryDirectory() as tmp_plain, tempfile.TemporaryDirectory() as tmp_k:
        source, run = make_world(Path(tmp_plain), args.samples, with_k=False)
        source_k, run_k = make_world(Path(tmp_k), args.samples, with_k=True)
        tokens = source.tokens()
        files = [(source.label_file(t), prediction_path(run.directory, t)) for t in tokens]

        def floor():
            for lab, pred in files:
                np.load(lab)
                with np.load(pred) as z:
                    {key: z[key] for key in z.files}

        def decode():
            for lab, pred in files:
                load_occupancy(lab, grid)
                read_prediction(pred, grid, 17)

        cases = [
            ("load files (floor)", floor),
            ("load + validate", decode),
            ("eval, no ranges", lambda: evaluate(source, [run], EvalConfig(grid, ()))),
            ("eval, 3 ranges", lambda: evaluate(source, [run], EvalConfig(grid, (25.0, 50.0, 100.0)))),
            ("eval, 3 ranges + k", lambda: evaluate(source_k, [run_k], EvalConfig(grid, (25.0, 50.0, 100.0)))),
        ]
        for name, fn in cases:
            seconds, peak = timed(fn, args.repeats)
            rows.append((name, args.samples / seconds, 1e3 * seconds / args.samples, peak / 2**20))
        label_kb = np.mean([os.path.getsize(lab) for lab, _ in files]) / 1024
        pred_kb = np.mean([os.path.getsize(p) for _, p in files]) / 1024

    floor_rate = rows[0][1]
    print(
        f"tacocc-eval throughput, {args.samples} samples of 200x200x16 (label file {label_kb:.0f} KB, "
        f"prediction file {pred_kb:.0f} KB), median of {args.repeats}, OPENBLAS_NUM_THREADS="
        f"{os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}"
    )
    print(f"{'path':<22}{'samples/s':>11}{'ms/sample':>11}{'x floor':>9}{'peak MB':>9}")
    for name, rate, ms, peak in rows:
        print(f"{name:<22}{rate:>11.1f}{ms:>11.2f}{floor_rate / rate:>9.2f}{peak:>9.1f}")


if __name__ == "__main__":
    main()
