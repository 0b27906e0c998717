"""Test data for the evaluation suite (imported by the tests as ``eval_testdata``): tiny nuScenes-like
tables (only those eval reads) with SurroundOcc label files, and an in-memory label source."""

from __future__ import annotations

import hashlib
import json
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from tacocc.occupancy import save_occupancy

VERSION = "v1.0-tiny"


def token_of(text: str) -> str:
    return hashlib.md5(text.encode()).hexdigest()


@dataclass
class TinyNuScenes:
    dataroot: Path
    occ_root: Path
    version: str
    tokens: List[str]  # the 'val' split, in the order the source must give
    scene_of: Dict[str, str]
    labels: Dict[str, np.ndarray]  # dense labels as loaded (255 where the file says noise)
    lidar_file: Dict[str, str]


def write_tiny_nuscenes(
    root: Path,
    scenes: Dict[str, Sequence[np.ndarray]],
    splits: Optional[Dict[str, List[str]]] = None,
    shuffle_seed: int = 0,
) -> TinyNuScenes:
    """``scenes``: scene name -> its keyframes' dense labels in time order. Writes scene/sample/sample_data
    tables (with camera keyframes and lidar sweeps that must be ignored, records shuffled), splits.json
    and one label file per keyframe. The returned ``tokens`` are those of ``splits['val']``."""
    dataroot, occ_root = root / "nuscenes", root / "occ"
    table_dir = dataroot / VERSION
    table_dir.mkdir(parents=True)
    scene_rows, sample_rows, sd_rows = [], [], []
    order: Dict[str, List[str]] = {}
    scene_of, labels, lidar_file = {}, {}, {}
    for s_i, (name, frames) in enumerate(scenes.items()):
        scene_token = token_of("scene" + name)
        tokens = [token_of(f"{name}-{f}") for f in range(len(frames))]
        order[name] = tokens
        scene_rows.append(
            {
                "token": scene_token,
                "name": name,
                "description": "",
                "log_token": token_of("log"),
                "nbr_samples": len(frames),
                "first_sample_token": tokens[0],
                "last_sample_token": tokens[-1],
            }
        )
        for f, (tok, dense) in enumerate(zip(tokens, frames)):
            ts = 1_533_151_600_000_000 + 10_000_000 * s_i + 500_000 * f
            sample_rows.append(
                {
                    "token": tok,
                    "timestamp": ts,
                    "scene_token": scene_token,
                    "prev": tokens[f - 1] if f else "",
                    "next": tokens[f + 1] if f + 1 < len(tokens) else "",
                }
            )
            lidar = f"n000-synth__LIDAR_TOP__{ts}.pcd.bin"
            sd_rows += [
                {
                    "token": token_of(tok + "lidar"),
                    "sample_token": tok,
                    "timestamp": ts,
                    "is_key_frame": True,
                    "filename": f"samples/LIDAR_TOP/{lidar}",
                    "fileformat": "pcd",
                },
                {
                    "token": token_of(tok + "cam"),
                    "sample_token": tok,
                    "timestamp": ts,
                    "is_key_frame": True,
                    "filename": f"samples/CAM_FRONT/n000-synth__CAM_FRONT__{ts}.jpg",
                    "fileformat": "jpg",
                },
                {
                    "token": token_of(tok + "sweep"),
                    "sample_token": tok,
                    "timestamp": ts - 50_000,
                    "is_key_frame": False,
                    "filename": f"sweeps/LIDAR_TOP/n000-synth__LIDAR_TOP__{ts - 50_000}.pcd.bin",
                    "fileformat": "pcd",
                },
            ]
            save_occupancy(occ_root / "samples" / f"{lidar}.npy", dense)
            scene_of[tok], labels[tok], lidar_file[tok] = name, dense, lidar
    rng = random.Random(shuffle_seed)
    for rows in (scene_rows, sample_rows, sd_rows):
        rng.shuffle(rows)
    for name, rows in (("scene", scene_rows), ("sample", sample_rows), ("sample_data", sd_rows)):
        (table_dir / f"{name}.json").write_text(json.dumps(rows))
    splits = splits if splits is not None else {"val": list(scenes), "train": []}
    (table_dir / "splits.json").write_text(json.dumps(splits))
    val = [t for name in splits.get("val", []) for t in order.get(name, [])]
    return TinyNuScenes(dataroot, occ_root, VERSION, val, scene_of, labels, lidar_file)


class MemoryLabels:
    """A label source over arrays held in memory (a test double of ``tacocc_eval.labels.LabelSource``)."""

    def __init__(
        self, labels: Dict[str, np.ndarray], scenes: Optional[Dict[str, str]] = None, order: Optional[List[str]] = None
    ):
        self._labels = labels
        self._scenes = scenes or {t: "scene-0" for t in labels}
        self._order = order or list(labels)
        self.description = f"memory ({len(labels)} samples)"

    def tokens(self) -> List[str]:
        return list(self._order)

    def labels(self, token: str) -> np.ndarray:
        return self._labels[token]

    def scene(self, token: str) -> str:
        return self._scenes[token]


def random_labels(rng: np.random.Generator, shape, occupied: float = 0.3, ignore: float = 0.05) -> np.ndarray:
    """Dense labels: free, classes 1..16 and 255 in the given fractions."""
    u = rng.random(shape)
    out = np.zeros(shape, dtype=np.uint8)
    occ = u < occupied
    out[occ] = rng.integers(1, 17, size=int(occ.sum()), dtype=np.uint8)
    out[(u >= occupied) & (u < occupied + ignore)] = 255
    return out


def noisy_prediction(rng: np.random.Generator, gt: np.ndarray, flip: float = 0.2) -> np.ndarray:
    """The labels with 255 made free and a fraction of voxels replaced by random 0..16."""
    pred = np.where(gt == 255, 0, gt).astype(np.uint8)
    change = rng.random(gt.shape) < flip
    pred[change] = rng.integers(0, 17, size=int(change.sum()), dtype=np.uint8)
    return pred
