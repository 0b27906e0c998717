"""A hand-made SemanticKITTI root for prep and eval tests: every value is known, nothing is rendered.

One sequence holds scans 0..5 (velodyne, image_2, calib.txt, poses.txt, times.txt) and voxel data for
the labelled scans 0 and 5. Scan f's velodyne file has a flat road at z = -1.73 m and a "car" block;
its voxel labels are road (raw 40) under x < 20 m, car (raw 10 at scan 0, raw 252 'moving-car' at scan
5) on the block, one 'outlier' voxel (raw 1 -> 255) and an invalid column.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Sequence

import cv2
import numpy as np

from tacocc import semantickitti as kitti

# Sequence 08's calibration (the KITTI odometry calib.txt), rounded.
P2 = np.array([[718.856, 0.0, 607.1928, 45.38225], [0.0, 718.856, 185.2157, -0.1130887], [0.0, 0.0, 1.0, 0.003779761]])
TR = np.array(
    [
        [-0.001857739, -0.9999659, -0.008039975, -0.004784029],
        [-0.006481465, 0.008051860, -0.9999466, -0.07337429],
        [0.9999773, -0.001805528, -0.006496203, -0.3339968],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
IMAGE_SIZE = (1241, 376)  # width, height
ROAD_VOXEL_Z = 1  # z index of the road voxels: -2 + 0.2 * 1 = -1.8 .. -1.6 holds z = -1.73
CAR = (slice(50, 60), slice(120, 130), slice(2, 10))  # 2 m x 2 m x 1.6 m at x = 10..12 m, y = -1.6..0.4 m
OUTLIER = (5, 5, 5)
INVALID_COLUMN = (200, 200)  # every z of this (x, y) column is invalid
SPEED = 1.0  # m per scan along x


def raw_labels(frame: int) -> np.ndarray:
    raw = np.zeros(kitti.GRID_SHAPE, np.uint16)
    raw[:100, :, ROAD_VOXEL_Z] = 40  # road for x < 20 m
    raw[CAR] = 10 if frame == 0 else 252
    raw[OUTLIER] = 1
    return raw


def expected_labels(frame: int) -> np.ndarray:
    """What prep must produce from ``raw_labels`` and the invalid mask: SSC classes, 255 ignore."""
    lab = np.zeros(kitti.GRID_SHAPE, np.uint8)
    lab[:100, :, ROAD_VOXEL_Z] = 9  # road
    lab[CAR] = 1  # car (252 moving-car -> car as well)
    lab[OUTLIER] = 255
    lab[INVALID_COLUMN[0], INVALID_COLUMN[1], :] = 255
    return lab


def invalid_mask() -> np.ndarray:
    inv = np.zeros(kitti.GRID_SHAPE, bool)
    inv[INVALID_COLUMN[0], INVALID_COLUMN[1], :] = True
    return inv


def scan_points(frame: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 4) float32: a road grid at z = -1.73 and points on the car block's faces, remission 0..1."""
    gx, gy = np.meshgrid(np.arange(2.0, 40.0, 0.4), np.arange(-20.0, 20.0, 0.4), indexing="ij")
    road = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.73)], axis=1)
    cx, cy = np.meshgrid(np.linspace(10.0, 11.95, 12), np.linspace(-1.55, 0.35, 12), indexing="ij")
    roof = np.stack([cx.ravel(), cy.ravel(), np.full(cx.size, -0.45)], axis=1)
    pts = np.concatenate([road, roof])
    remission = rng.uniform(0.0, 1.0, len(pts))
    return np.concatenate([pts, remission[:, None]], axis=1).astype(np.float32)


def write_sequence(
    root: Path,
    sequence: str = "08",
    labelled: Sequence[int] = (0, 5),
    with_labels: bool = True,
    scans: int = 6,
    seed: int = 0,
) -> Path:
    """Write one sequence under ``root/sequences/<sequence>``; returns the sequence folder."""
    rng = np.random.default_rng(seed)
    seq = Path(root) / "sequences" / sequence
    for sub in ("velodyne", "image_2", "voxels"):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    P = {"P0": P2.copy(), "P1": P2.copy(), "P2": P2, "P3": P2.copy()}
    (seq / "calib.txt").write_text(kitti.format_calib(P, TR))
    poses = []
    for f in range(scans):
        velo = np.eye(4)
        velo[0, 3] = SPEED * f
        cam = TR @ velo @ np.linalg.inv(TR)  # velodyne pose -> camera-0 pose (KITTI's poses.txt)
        poses.append(" ".join(f"{v:.9e}" for v in cam[:3].ravel()))
    (seq / "poses.txt").write_text("\n".join(poses) + "\n")
    (seq / "times.txt").write_text("\n".join(f"{0.1 * f:.6e}" for f in range(scans)) + "\n")
    for f in range(scans):
        scan_points(f, rng).tofile(seq / "velodyne" / f"{f:06d}.bin")
        img = rng.integers(0, 255, (IMAGE_SIZE[1], IMAGE_SIZE[0], 3), dtype=np.uint8)
        img[: IMAGE_SIZE[1] // 3] = (235, 206, 135)  # a sky band on top (BGR)
        cv2.imwrite(str(seq / "image_2" / f"{f:06d}.png"), img)
    for f in labelled:
        stem = seq / "voxels" / f"{f:06d}"
        kitti.write_packed(stem.with_suffix(".bin"), raw_labels(f) != 0)
        if with_labels:
            kitti.write_raw_label(stem.with_suffix(".label"), raw_labels(f))
            kitti.write_packed(stem.with_suffix(".invalid"), invalid_mask())
            kitti.write_packed(stem.with_suffix(".occluded"), np.zeros(kitti.GRID_SHAPE, bool))
    return seq


def write_root(root: Path, splits: Dict[str, Sequence[str]] = None) -> Path:
    """Sequence 08 labelled (val) and 11 unlabelled (test), as in the SSC benchmark."""
    write_sequence(root, "08")
    write_sequence(root, "11", with_labels=False, seed=1)
    return Path(root)
