"""Reading a nuScenes dataroot through nuscenes-devkit into plain, picklable work items.

The main process opens the devkit once and resolves, for every keyframe, the files and transforms its
prep needs (`SampleTask`); worker processes get only those, never a `NuScenes` object, so a process pool
costs no table loading per worker (trainval's tables take tens of seconds and gigabytes to load).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from tacocc.errors import DataError
from tacocc.geometry import pose_matrix
from tacocc.occ3d import labels_path as occ3d_labels_path
from tacocc.occupancy import label_path

LIDAR = "LIDAR_TOP"
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


@dataclass(frozen=True)
class SweepRef:
    """One lidar file and where its sensor was: sensor -> ego (calibration) and ego -> global (pose)."""

    path: str
    timestamp: int
    sensor_to_ego: np.ndarray
    ego_to_global: np.ndarray


@dataclass(frozen=True)
class CameraRef:
    channel: str
    path: str
    timestamp: int
    intrinsic: np.ndarray  # (3, 3) for an image of width x height
    width: int  # 0: the intrinsics belong to the file whatever its size (KITTI calib.txt)
    height: int
    sensor_to_ego: np.ndarray
    ego_to_global: np.ndarray


@dataclass(frozen=True)
class SampleTask:
    """Everything prep needs for one keyframe, resolved from the tables."""

    token: str
    scene_token: str
    scene_name: str
    split: str
    timestamp: int
    sweeps: List[SweepRef]  # the keyframe first, then earlier sweeps, newest first
    cameras: List[CameraRef] = field(default_factory=list)
    label_path: str = ""  # empty: an unlabelled (test) frame
    invalid_path: str = ""  # SemanticKITTI: the voxels/*.invalid mask (empty for nuScenes)

    @property
    def keyframe(self) -> SweepRef:
        return self.sweeps[0]


def read_splits(dataroot: Path, version: str) -> Dict[str, List[str]]:
    """``<dataroot>/<version>/splits.json``: {split name: [scene names]}; a clear error if malformed."""
    path = Path(dataroot) / version / "splits.json"
    if not path.is_file():
        raise DataError(path, 'no splits.json: list your splits there as {"train": [scene names], "val": [...]}')
    try:
        splits = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(path, f"not valid JSON ({exc})") from None
    if not isinstance(splits, dict) or not all(
        isinstance(v, list) and all(isinstance(s, str) for s in v) for v in splits.values()
    ):
        raise DataError(path, "must map split names to lists of scene names")
    return splits


def open_nuscenes(dataroot: Path, version: str):
    """A devkit `NuScenes`, with the devkit's own failures turned into one-line errors naming the path."""
    from nuscenes.nuscenes import NuScenes

    table_root = Path(dataroot) / version
    if not table_root.is_dir():
        raise DataError(table_root, "no such nuScenes version folder (check --dataroot and --version)")
    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        # the devkit's message has the position but not the file: find the table that does not parse
        bad = _unparsable_table(table_root)
        if bad is not None:
            raise DataError(bad[0], f"not valid JSON: {bad[1]} (a truncated or damaged table file)") from None
        raise DataError(
            table_root, f"nuscenes-devkit could not load the tables ({type(exc).__name__}: {exc})"
        ) from None
    except (AssertionError, FileNotFoundError, KeyError) as exc:
        raise DataError(
            table_root, f"nuscenes-devkit could not load the tables ({type(exc).__name__}: {exc})"
        ) from None


def _unparsable_table(table_root: Path):
    """(path, reason) of the first ``*.json`` table under ``table_root`` that does not parse, or None.
    Only called after a failure, so the tables are parsed a second time only then."""
    for path in sorted(Path(table_root).glob("*.json")):
        try:
            with open(path, "rb") as f:
                json.load(f)
        except json.JSONDecodeError as exc:
            return path, f"{exc.msg} at line {exc.lineno}, column {exc.colno}"
        except UnicodeDecodeError as exc:
            return path, f"not UTF-8 text ({exc.reason} at byte {exc.start})"
    return None


def _sweep_ref(nusc, sd: dict) -> SweepRef:
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    return SweepRef(str(Path(nusc.dataroot) / sd["filename"]), int(sd["timestamp"]), pose_matrix(cs), pose_matrix(ep))


def build_tasks(
    nusc,
    splits: Dict[str, List[str]],
    wanted: Optional[Sequence[str]],
    occ_root: Optional[Path],
    nsweeps: int,
    occ3d_root: Optional[Path] = None,
) -> List[SampleTask]:
    """Work items for every keyframe of the wanted splits, in a fixed order: split as listed, scene as
    listed in the split, keyframes in time order. Unknown split or scene names are errors. The labels are
    SurroundOcc's under ``occ_root``, or Occ3D's ``gts/<scene>/<token>/labels.npz`` under ``occ3d_root``."""
    names = list(wanted) if wanted else list(splits)
    by_name = {s["name"]: s for s in nusc.scene}
    tasks: List[SampleTask] = []
    seen = set()
    for split in names:
        if split not in splits:
            raise DataError(
                Path(nusc.dataroot) / nusc.version / "splits.json", f"no split {split!r} (has: {', '.join(splits)})"
            )
        for scene_name in splits[split]:
            if scene_name not in by_name:
                raise DataError(
                    Path(nusc.dataroot) / nusc.version / "splits.json",
                    f"split {split!r} lists unknown scene {scene_name!r}",
                )
            if scene_name in seen:
                continue
            seen.add(scene_name)
            scene = by_name[scene_name]
            token = scene["first_sample_token"]
            while token:
                sample = nusc.get("sample", token)
                tasks.append(_task(nusc, sample, scene, split, occ_root, nsweeps, occ3d_root))
                token = sample["next"]
    return tasks


def camera_refs(nusc, sample: dict) -> Tuple[CameraRef, ...]:
    """The sample's camera keyframes (those of `CAMERAS` it has, in that order) with their calibration and poses."""
    cams = []
    for ch in CAMERAS:
        if ch not in sample["data"]:
            continue
        csd = nusc.get("sample_data", sample["data"][ch])
        cs = nusc.get("calibrated_sensor", csd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", csd["ego_pose_token"])
        cams.append(
            CameraRef(
                ch,
                str(Path(nusc.dataroot) / csd["filename"]),
                int(csd["timestamp"]),
                np.asarray(cs["camera_intrinsic"], float),
                int(csd["width"]),
                int(csd["height"]),
                pose_matrix(cs),
                pose_matrix(ep),
            )
        )
    return tuple(cams)


def _task(
    nusc,
    sample: dict,
    scene: dict,
    split: str,
    occ_root: Optional[Path],
    nsweeps: int,
    occ3d_root: Optional[Path] = None,
) -> SampleTask:
    sd = nusc.get("sample_data", sample["data"][LIDAR])
    sweeps = [_sweep_ref(nusc, sd)]
    prev = sd["prev"]
    while prev and len(sweeps) < nsweeps:
        psd = nusc.get("sample_data", prev)
        sweeps.append(_sweep_ref(nusc, psd))
        prev = psd["prev"]
    cams = list(camera_refs(nusc, sample))
    labels = (
        occ3d_labels_path(occ3d_root, scene["name"], sample["token"])
        if occ3d_root is not None
        else label_path(occ_root, sd["filename"])
    )
    return SampleTask(
        sample["token"], scene["token"], scene["name"], split, int(sample["timestamp"]), sweeps, cams, str(labels)
    )
