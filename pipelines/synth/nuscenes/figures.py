"""Pictures of a generated dataset: the six cameras of a keyframe, and a BEV of its labels."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from tacocc.classes import EMPTY, IGNORE, colorize
from tacocc.grid import GridSpec
from tacocc.occupancy import load_occupancy

# nuScenes' usual 2 x 3 arrangement, as seen from the driver's seat.
CAMERA_GRID = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))


def camera_montage(images: dict) -> np.ndarray:
    """{channel: (H, W, 3) uint8 RGB} -> (2H, 3W, 3) montage in the nuScenes layout."""
    rows = [np.concatenate([images[ch] for ch in row], axis=1) for row in CAMERA_GRID]
    return np.concatenate(rows, axis=0)


def bev_labels(labels: np.ndarray) -> np.ndarray:
    """(X, Y, Z) labels -> (Y, X, 3) RGB image of the top-most non-empty voxel per column, drawn with
    +y (forward for LIDAR_TOP) up and +x (right) to the right; columns with nothing stay white."""
    occupied = (labels != EMPTY) & (labels != IGNORE)
    z = labels.shape[2]
    top = z - 1 - np.argmax(occupied[:, :, ::-1], axis=2)
    has = occupied.any(axis=2)
    cls = np.take_along_axis(labels, top[:, :, None], axis=2)[:, :, 0]
    cls = np.where(has, cls, EMPTY)
    return colorize(cls.T[::-1])


def save_png(path: Path, rgb: np.ndarray, scale: int = 1) -> None:
    import cv2

    if scale > 1:
        rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), rgb[:, :, ::-1])


def sample_pictures(
    dataroot: Path, occ_root: Path, version: str, sample_index: int, out_dir: Path, grid: GridSpec
) -> Sequence[Path]:
    """Write ``cameras.png`` and ``labels_bev.png`` for the n-th sample (in table order) of a dataset."""
    import json

    import cv2

    samples = json.loads((dataroot / version / "sample.json").read_text())
    data = json.loads((dataroot / version / "sample_data.json").read_text())
    token = samples[sample_index]["token"]
    files = {
        d["filename"].split("/")[1]: d["filename"] for d in data if d["sample_token"] == token and d["is_key_frame"]
    }
    images = {ch: cv2.imread(str(dataroot / files[ch]))[:, :, ::-1] for row in CAMERA_GRID for ch in row}
    labels = load_occupancy(occ_root / "samples" / (Path(files["LIDAR_TOP"]).name + ".npy"), grid)
    out_dir = Path(out_dir)
    cam_path, bev_path = out_dir / "cameras.png", out_dir / "labels_bev.png"
    save_png(cam_path, camera_montage(images))
    save_png(bev_path, bev_labels(labels), scale=2)
    return cam_path, bev_path


def main(argv=None) -> int:
    """`python -m tacocc_prep.synth.nuscenes.figures DIR [--sample N] [--out DIR]`: the README's two pictures."""
    import argparse
    import json

    from tacocc.grid import nuscenes_occ_grid

    ap = argparse.ArgumentParser(prog="python -m tacocc_prep.synth.nuscenes.figures", description=main.__doc__)
    ap.add_argument("data", type=Path, help="a `tacocc-prep synth` output directory")
    ap.add_argument("--sample", type=int, default=0, help="index of the keyframe in sample.json")
    ap.add_argument("--out", type=Path, default=None, help="where to write the PNGs (default: DATA/figures)")
    args = ap.parse_args(argv)
    summary = json.loads((args.data / "synth_config.json").read_text())
    paths = sample_pictures(
        args.data / summary["dataroot"],
        args.data / summary["occ_root"],
        summary["config"]["version"],
        args.sample,
        args.out or args.data / "figures",
        nuscenes_occ_grid(),
    )
    for p in paths:
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
