"""Shared by the lidar tests: the nuScenes calibration, reason codes and small clouds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tacocc.geometry import make_transform
from tacocc_prep.lidar import REASONS, LidarConfig

# nuScenes LIDAR_TOP calibration: sensor x -> ego -y, sensor y -> ego x, at (0.94, 0, 1.84) m.
LIDAR_TO_EGO = make_transform(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), (0.943713, 0.0, 1.84023))
FAR_EGO = make_transform(np.eye(3), (1000.0, 0.0, 0.0))  # a calibration that keeps the ego box off a test cloud
NO_OUTLIERS = LidarConfig(outlier_min_neighbors=0)
CODE = {name: i + 1 for i, name in enumerate(REASONS)}


def ego_to_lidar(p_ego) -> np.ndarray:
    p = np.asarray(p_ego, dtype=np.float64).reshape(-1, 3)
    inv = np.linalg.inv(LIDAR_TO_EGO)
    return p @ inv[:3, :3].T + inv[:3, 3]


def cloud(xyz) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    return np.concatenate([xyz, np.zeros((len(xyz), 2))], axis=1).astype(np.float32)


def truth_flags(synth_dir: Path, sweeps) -> np.ndarray:
    flags = np.empty(len(sweeps.points), np.uint8)
    for f, name in enumerate(sweeps.files):
        truth = np.load(synth_dir / "ground_truth" / "lidar" / (Path(name).name + ".npy"))
        rows = sweeps.source_file == f
        flags[rows] = truth[sweeps.source_index[rows], 0]
    return flags


def transform(T, xyz):
    return xyz @ T[:3, :3].T + T[:3, 3]
