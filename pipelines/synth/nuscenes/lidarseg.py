"""nuScenes-lidarseg for the synthetic world's keyframes: one label per lidar point in the 32-class taxonomy.

Layout, as nuScenes-lidarseg ships it and nuscenes-devkit reads it:

    <dataroot>/lidarseg/<version>/<sample_data token>_lidarseg.bin   uint8 per point of the keyframe's .pcd.bin
    <dataroot>/<version>/lidarseg.json                               [{token, sample_data_token, filename}]

The category indices are those of ``category.json`` (`nuscenes_vocab.CATEGORIES`, each with its ``index``).
The devkit asserts that the folder holds exactly as many label files as ``lidarseg.json`` has records, so
the table is written from the scenes' records after all files exist.

The world knows what every ray hit: a static surface's class (flat.*, static.*), an agent (its box
category, ``vehicle.car``, ``human.pedestrian.adult``...), an injected spurious return (``noise``) or the
ego's own body (``vehicle.ego``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from tacocc.classes import CLASS_INDEX
from tacocc.io import write_bytes_atomic, write_text_atomic

from .records import SceneRecord
from .vocab import CATEGORY_INDEX

LIDARSEG_DIR = "lidarseg"
TABLE = "lidarseg.json"

# The world's static surfaces (occupancy classes) -> nuScenes-lidarseg category names.
STATIC_CATEGORY = {
    "driveable_surface": "flat.driveable_surface",
    "other_flat": "flat.other",
    "sidewalk": "flat.sidewalk",
    "terrain": "flat.terrain",
    "manmade": "static.manmade",
    "vegetation": "static.vegetation",
}
FLAG_NOISE, FLAG_EGO = 1, 2  # ground_truth/lidar flags (lidar.LidarSweep.flags)


def _static_lut() -> np.ndarray:
    lut = np.full(256, 255, np.uint8)  # 255: a class with no static surface (an agent class hit without instance)
    for name, category in STATIC_CATEGORY.items():
        lut[CLASS_INDEX[name]] = CATEGORY_INDEX[category]
    return lut


_STATIC_LUT = _static_lut()


def point_labels(flags: np.ndarray, cls: np.ndarray, instance: np.ndarray, agent_categories: dict) -> np.ndarray:
    """(N,) uint8 lidarseg indices of one sweep's points.

    ``flags`` (N,) 0 real / 1 spurious / 2 ego body; ``cls`` (N,) the occupancy class hit; ``instance``
    (N,) the agent's instance number (-1 static); ``agent_categories`` {instance number: category name}."""
    flags, cls, instance = np.asarray(flags), np.asarray(cls), np.asarray(instance)
    out = _STATIC_LUT[cls.astype(np.int64)]
    for number, category in agent_categories.items():
        out[instance == number] = CATEGORY_INDEX[category]
    out[flags == FLAG_NOISE] = CATEGORY_INDEX["noise"]
    out[flags == FLAG_EGO] = CATEGORY_INDEX["vehicle.ego"]
    if (out == 255).any():
        raise ValueError(f"{int((out == 255).sum())} real returns hit a surface with no lidarseg category")
    return out


def label_path(dataroot: Path, version: str, sample_data_token: str) -> Path:
    return Path(dataroot) / LIDARSEG_DIR / version / f"{sample_data_token}_lidarseg.bin"


def write_labels(dataroot: Path, version: str, sample_data_token: str, labels: np.ndarray) -> Path:
    """One keyframe's ``<token>_lidarseg.bin`` (uint8 per point, the order of its .pcd.bin), atomically."""
    path = label_path(dataroot, version, sample_data_token)
    write_bytes_atomic(path, np.ascontiguousarray(labels, np.uint8).tobytes())
    return path


def write_table(
    dataroot: Path, version: str, scenes: Sequence[SceneRecord], seed: int, channel: str = "LIDAR_TOP"
) -> int:
    """``<version>/lidarseg.json`` for every keyframe of ``scenes`` (token = sample_data token, as in
    nuScenes-lidarseg); every file must exist. Returns the number of records."""
    from .tables import make_token

    rows = []
    for scene in scenes:
        for sample in scene.samples:
            token = make_token(seed, "sample_data", scene.name, channel, sample.key_data[channel].timestamp)
            path = label_path(dataroot, version, token)
            if not path.is_file():
                raise FileNotFoundError(f"{path}: lidarseg file missing for {scene.name}")
            rows.append(
                {"token": token, "sample_data_token": token, "filename": f"{LIDARSEG_DIR}/{version}/{path.name}"}
            )
    write_text_atomic(Path(dataroot) / version / TABLE, json.dumps(rows, indent=2, sort_keys=True) + "\n")
    return len(rows)
