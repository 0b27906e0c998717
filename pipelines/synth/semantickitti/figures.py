"""Pictures of a synthetic SemanticKITTI frame: image_2 with its label voxels, and a BEV of the labels.

`python -m tacocc_prep.synth.semantickitti.figures DIR [--sequence 00] [--frame 0] [--out DIR/figures]` reads the
files exactly as a user's SemanticKITTI copy lays them out (calib.txt, image_2, voxels/*.label and
*.invalid; a test sequence's labels from the hidden truth) and writes two PNGs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Optional, Sequence, Tuple

import numpy as np

from tacocc.grid import GridSpec, semantickitti_grid
from tacocc.semantickitti import (
    IGNORE,
    palette,
    read_calib,
    read_packed,
    read_raw_label,
    remap_labels,
    velodyne_to_camera2,
)

INVALID_GREY = (200, 200, 200)


def _lut() -> np.ndarray:
    lut = np.zeros((256, 3), np.uint8)
    lut[:20] = np.asarray(palette(), np.uint8)
    lut[IGNORE] = (0, 0, 0)
    return lut


def overlay_labels(
    image: np.ndarray, ssc: np.ndarray, K: np.ndarray, velo_to_cam: np.ndarray, grid: GridSpec, alpha: float = 0.6
) -> np.ndarray:
    """(H, W, 3) RGB with the occupied voxels of (X, Y, Z) SSC labels splatted on it in the SSC palette:
    far voxels first so that near ones cover them; each splat about the voxel's projected size."""
    H, W = image.shape[:2]
    idx = np.argwhere((ssc != 0) & (ssc != IGNORE))
    p = grid.index_to_world(idx) @ velo_to_cam[:3, :3].T + velo_to_cam[:3, 3]
    front = p[:, 2] > 0.5
    idx, p = idx[front], p[front]
    uv = p @ K.T
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    half = np.clip(np.ceil(K[0, 0] * grid.size[0] / 2 / p[:, 2]), 1, 12).astype(int)
    order = np.argsort(-p[:, 2], kind="stable")
    colour = np.full((H, W, 3), -1, np.int32)
    lut = _lut()
    for i in order:  # painter's algorithm; a few 10k voxels, each a small square
        x0, x1 = int(u[i]) - half[i] + 1, int(u[i]) + half[i]
        y0, y1 = int(v[i]) - half[i] + 1, int(v[i]) + half[i]
        if x1 < 0 or y1 < 0 or x0 >= W or y0 >= H:
            continue
        colour[max(0, y0) : min(H, y1), max(0, x0) : min(W, x1)] = lut[ssc[tuple(idx[i])]]
    painted = colour[:, :, 0] >= 0
    out = image.astype(np.float64)
    out[painted] = (1 - alpha) * out[painted] + alpha * colour[painted]
    return out.round().astype(np.uint8)


def bev_labels(ssc: np.ndarray, invalid: Optional[np.ndarray] = None) -> np.ndarray:
    """(X, Y, Z) SSC labels -> (X, Y, 3) RGB: the top-most occupied voxel per column, forward (+x) up and
    left (+y) to the left as seen from above; empty columns white, wholly invalid ones grey."""
    occupied = (ssc != 0) & (ssc != IGNORE)
    top = ssc.shape[2] - 1 - np.argmax(occupied[:, :, ::-1], axis=2)
    cls = np.take_along_axis(ssc, top[:, :, None], axis=2)[:, :, 0]
    rgb = _lut()[np.where(occupied.any(axis=2), cls, 0)]
    if invalid is not None:
        rgb[~occupied.any(axis=2) & invalid.all(axis=2)] = INVALID_GREY
    return rgb[::-1, ::-1]


def frame_pictures(data: Path, sequence: str, frame: int, out_dir: Path) -> Tuple[Path, Path]:
    """Write ``kitti_image_2_labels.png`` and ``kitti_labels_bev.png`` for one labelled frame."""
    import cv2

    summary = json.loads((data / "semantickitti_synth.json").read_text())
    seq = data / summary["root"] / "sequences" / sequence
    name = f"{frame:06d}"
    label_dir = seq / "voxels"
    if not (label_dir / f"{name}.label").is_file():  # a test sequence: the labels are hidden
        label_dir = data / summary["ground_truth"] / "sequences" / sequence / "voxels"
    ssc = remap_labels(read_raw_label(label_dir / f"{name}.label"))
    invalid = read_packed(label_dir / f"{name}.invalid")
    K, l2c = velodyne_to_camera2(read_calib(seq / "calib.txt"))
    image = cv2.imread(str(seq / "image_2" / f"{name}.png"))[:, :, ::-1]
    grid = semantickitti_grid()
    out_dir.mkdir(parents=True, exist_ok=True)
    cam_path, bev_path = out_dir / "kitti_image_2_labels.png", out_dir / "kitti_labels_bev.png"
    cv2.imwrite(str(cam_path), overlay_labels(image, ssc, K, l2c, grid)[:, :, ::-1])
    bev = bev_labels(ssc, invalid)
    cv2.imwrite(str(bev_path), np.repeat(np.repeat(bev, 2, axis=0), 2, axis=1)[:, :, ::-1])
    return cam_path, bev_path


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tacocc_prep.synth.semantickitti.figures", description=__doc__.splitlines()[0]
    )
    ap.add_argument("data", type=Path, help="a `tacocc-prep synth --layout semantickitti` output directory")
    ap.add_argument("--sequence", default="00", help="sequence folder name")
    ap.add_argument("--frame", type=int, default=0, help="labelled scan id (a multiple of 5)")
    ap.add_argument("--out", type=Path, default=None, help="where to write the PNGs (default: DATA/figures)")
    args = ap.parse_args(argv)
    if args.frame % 5:
        ap.error(f"--frame {args.frame}: labelled frames are every 5th scan (0, 5, 10, ...)")
    for p in frame_pictures(args.data, args.sequence, args.frame, args.out or args.data / "figures"):
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
