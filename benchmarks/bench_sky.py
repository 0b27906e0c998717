"""Sky masks against the synthetic world's ground truth, beside two trivial baselines, per lighting.

    .venv/bin/python benchmarks/bench_sky.py [DATASET] [--scenes 4 --frames 4 --image-size 400x225]

DATASET is a `tacocc-prep synth` output; without it one is generated into a temporary directory with
the options given (sweeps 0: the lidar plays no part). The truth for `samples/<CH>/<stem>.jpg` is
`ground_truth/cameras/<CH>/<stem>_class.png == 255` (no ray hit); each image's lighting comes from its
scene (`ground_truth/scenes.json`, joined through the log file name).

Methods: `sky_mask` (pipelines/sky.py); "top 40%" (rows above 40% of the height); "bright top"
(pixels above the Otsu threshold of the gray image, in components touching the top border).
Columns: pooled IoU, precision and recall sum intersections and unions over all images of a lighting;
mean IoU averages per-image IoU over the images whose true sky covers at least 1% of the image (an
image with a sliver of sky makes its IoU a coin toss); "no-sky ok" counts, among the images with less
than 0.5% true sky, those whose mask is as small. Time per image on one thread (OpenCV and BLAS
limited to one), image decoding excluded: wall time and the process's CPU time (the steadier of the two
on a shared machine).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

LIGHTINGS = ("day", "dusk", "night")


def load_images(root: Path):
    """[(lighting, RGB image, true sky mask)] for every keyframe camera image under ``root``."""
    tables = root / "nuscenes" / "v1.0-trainval"
    logfile = {r["token"]: r["logfile"] for r in json.loads((tables / "log.json").read_text())}
    lighting = {s["name"]: s["lighting"] for s in json.loads((root / "ground_truth" / "scenes.json").read_text())}
    log_lighting = {logfile[s["log_token"]]: lighting[s["name"]]
                    for s in json.loads((tables / "scene.json").read_text())}
    out = []
    for jpg in sorted((root / "nuscenes" / "samples").glob("CAM_*/*.jpg")):
        cls = root / "ground_truth" / "cameras" / jpg.parent.name / f"{jpg.stem}_class.png"
        image = cv2.cvtColor(cv2.imread(str(jpg), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        out.append((log_lighting[jpg.name.split("__")[0]], image, cv2.imread(str(cls), cv2.IMREAD_UNCHANGED) == 255))
    return out


def top_fraction(image_rgb: np.ndarray, fraction: float = 0.4) -> np.ndarray:
    mask = np.zeros(image_rgb.shape[:2], bool)
    mask[: int(round(fraction * image_rgb.shape[0]))] = True
    return mask


def bright_top(image_rgb: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY)
    _, bright = cv2.threshold(gray, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    _, lbl = cv2.connectedComponents(bright, connectivity=4)
    top = np.unique(lbl[0][bright[0] > 0])
    return np.isin(lbl, top[top > 0])


def evaluate(method, images):
    """{lighting: row of the table}; the first call of ``method`` is a warm-up and not timed."""
    method(images[0][1])
    acc = {}
    for lighting, image, truth in images:
        t0, c0 = time.perf_counter(), time.process_time()
        mask = method(image)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        a = acc.setdefault(lighting, dict(n=0, inter=0, union=0, pred=0, true=0, ious=[], nosky=0, nosky_ok=0,
                                          t=0.0, cpu=0.0))
        inter, union = int((mask & truth).sum()), int((mask | truth).sum())
        a["n"] += 1
        a["inter"] += inter
        a["union"] += union
        a["pred"] += int(mask.sum())
        a["true"] += int(truth.sum())
        a["t"] += dt
        a["cpu"] += dc
        if truth.mean() >= 0.01:
            a["ious"].append(inter / union)
        if truth.mean() < 0.005:
            a["nosky"] += 1
            a["nosky_ok"] += int(mask.mean() < 0.005)
    return acc


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset", nargs="?", type=Path, help="a tacocc-prep synth output (default: generate one)")
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--image-size", default="400x225")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    cv2.setNumThreads(1)

    from pipelines.sky import sky_mask

    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset
        if root is None:
            from pipelines.cli import main as prep

            root = Path(tmp) / "synth"
            prep(["synth", "--out", str(root), "--scenes", str(args.scenes), "--frames", str(args.frames),
                  "--sweeps", "0", "--image-size", args.image_size, "--seed", str(args.seed), "--quiet"])
        images = load_images(root)
    h, w = images[0][1].shape[:2]
    print(f"{len(images)} images of {w}x{h} from {args.dataset or 'a generated dataset'}\n")
    print("| method | lighting | images | mean IoU | pooled IoU | precision | recall | no-sky ok | ms/image | cpu ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, method in [("sky_mask", sky_mask), ("top 40%", top_fraction), ("bright top", bright_top)]:
        acc = evaluate(method, images)
        for lighting in [lt for lt in LIGHTINGS if lt in acc]:
            a = acc[lighting]
            mean_iou = f"{np.mean(a['ious']):.3f}" if a["ious"] else "-"
            print(f"| {name} | {lighting} | {a['n']} | {mean_iou} | {a['inter'] / max(a['union'], 1):.3f} "
                  f"| {a['inter'] / max(a['pred'], 1):.3f} | {a['inter'] / max(a['true'], 1):.3f} "
                  f"| {a['nosky_ok']}/{a['nosky']} | {1e3 * a['t'] / a['n']:.2f} | {1e3 * a['cpu'] / a['n']:.2f} |")


if __name__ == "__main__":
    main()
