"""Hand-made scenes for the labels pipeline: lidar files, lidarseg files and a `SceneTask`, no tables.

The ego stands still at global (100, 200, 0) with its lidar 1.84 m up and unrotated, so the lidar frame
is the ego frame raised by 1.84 m: the ground (ego z = 0) lies at lidar z = -1.84, in voxel layer 6 of
the label grid ([-2.0, -1.5) m).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

from tacocc.geometry import make_transform
from tacocc_prep.labels.boxes import SceneAnnotations
from tacocc_prep.labels.classmap import lidarseg_lut
from tacocc_prep.labels.scene_reader import KeyframeOutput, LidarFrame, SceneTask
from tacocc_prep.synth.nuscenes.vocab import CATEGORIES, CATEGORY_INDEX

SENSOR_TO_EGO = make_transform(np.eye(3), (0.0, 0.0, 1.84))
EGO_TO_GLOBAL = make_transform(np.eye(3), (100.0, 200.0, 0.0))
LIDAR_TO_GLOBAL = EGO_TO_GLOBAL @ SENSOR_TO_EGO
GROUND_Z = -1.84  # lidar frame


def plane(lo: float = -9.95, hi: float = 9.95, step: float = 0.1, z: float = GROUND_Z) -> np.ndarray:
    """Points on a square of the ground, every ``step`` metres, lidar frame."""
    a = np.arange(lo, hi + 1e-9, step)
    x, y = np.meshgrid(a, a, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def box_surface(center: Sequence[float], lwh: Sequence[float], step: float = 0.1) -> np.ndarray:
    """Points on the four sides and the top of an axis-aligned box (no bottom), lidar frame."""
    c, (l, w, h) = np.asarray(center, float), lwh
    xs = np.arange(-l / 2, l / 2 + 1e-9, step)
    ys = np.arange(-w / 2, w / 2 + 1e-9, step)
    zs = np.arange(-h / 2, h / 2 + 1e-9, step)
    faces = []
    for x in (-l / 2, l / 2):
        Y, Z = np.meshgrid(ys, zs, indexing="ij")
        faces.append(np.stack([np.full(Y.size, x), Y.ravel(), Z.ravel()], 1))
    for y in (-w / 2, w / 2):
        X, Z = np.meshgrid(xs, zs, indexing="ij")
        faces.append(np.stack([X.ravel(), np.full(X.size, y), Z.ravel()], 1))
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    faces.append(np.stack([X.ravel(), Y.ravel(), np.full(X.size, h / 2)], 1))
    return np.concatenate(faces) + c


def write_lidar(path: Path, points: np.ndarray) -> None:
    data = np.zeros((len(points), 5), np.float32)
    data[:, :3] = points
    path.parent.mkdir(parents=True, exist_ok=True)
    data.tofile(path)


def build_task(
    root: Path,
    files: List[Tuple[float, bool, np.ndarray, Optional[np.ndarray]]],
    boxes: List[List[Tuple[Sequence[float], Sequence[float], str]]],
    out: Path,
) -> SceneTask:
    """``files``: (time s, is keyframe, points (N, 3) lidar frame, lidarseg indices (N,) or None) in time
    order, starting and ending with a keyframe; ``boxes``: per keyframe, (centre, (w, l, h), category) in
    the lidar frame (all boxes unrotated; one instance per position in the list)."""
    frames, keyframes = [], []
    key_times = [t for t, key, _, _ in files if key]
    sample = 0
    for i, (t, key, pts, seg) in enumerate(files):
        ts = 1_000_000 + int(round(t * 1e6))
        name = f"{'samples' if key else 'sweeps'}/LIDAR_TOP/hand__LIDAR_TOP__{ts}.pcd.bin"
        write_lidar(root / name, pts)
        seg_path = ""
        if key and seg is not None:
            seg_path = str(root / "lidarseg" / f"sd{i}_lidarseg.bin")
            Path(seg_path).parent.mkdir(parents=True, exist_ok=True)
            np.asarray(seg, np.uint8).tofile(seg_path)
        frames.append(
            LidarFrame(
                str(root / name), f"sd{i}", ts, sample, f"sample{sample}", key, SENSOR_TO_EGO, EGO_TO_GLOBAL, seg_path
            )
        )
        if key:
            label = out / "samples" / (Path(name).name + ".npy")
            keyframes.append(
                KeyframeOutput(f"sample{sample}", i, str(label), str(label).replace(".npy", ".visibility.npz"))
            )
            sample += 1
    rows = [
        (k, j, np.asarray(c, float) + LIDAR_TO_GLOBAL[:3, 3], wlh, cat)
        for k, per in enumerate(boxes)
        for j, (c, wlh, cat) in enumerate(per)
    ]
    cats = {}
    for _, j, _, _, cat in rows:
        cats.setdefault(j, cat)
    from tacocc_prep.labels.classmap import category_class

    ann = SceneAnnotations(
        np.array([1_000_000 + int(round(t * 1e6)) for t in key_times], np.int64),
        np.array([r[0] for r in rows], np.int64),
        np.array([r[1] for r in rows], np.int64),
        np.array([r[2] for r in rows]).reshape(-1, 3),
        np.array([r[3] for r in rows], float).reshape(-1, 3),
        np.tile([1.0, 0, 0, 0], (len(rows), 1)),
        np.array([category_class(cats[j]) for j in sorted(cats)], np.uint8),
        tuple(f"inst{j}" for j in sorted(cats)),
    )
    return SceneTask(
        "hand",
        "scene-token",
        "train",
        tuple(frames),
        tuple(keyframes),
        ann,
        lidarseg_lut({i: n for i, n, _ in CATEGORIES}),
    )


DRIVEABLE = CATEGORY_INDEX["flat.driveable_surface"]
CAR = CATEGORY_INDEX["vehicle.car"]
