"""A nuScenes dataroot -> one plain, picklable work item per scene for `tacocc-prep labels`.

The main process reads the tables once with nuscenes-devkit and resolves, per scene, every LIDAR_TOP
file from its first keyframe to its last (keyframes and the sweeps between them, in time order) with its
calibration and ego pose, the lidarseg file of each keyframe, the scene's annotations as arrays
(`boxes.SceneAnnotations`, so that workers interpolate boxes for sweeps without the devkit) and, for
``--visibility``, the keyframes' cameras. Workers get these items, never a `NuScenes` object.

Sweeps before the first keyframe and after the last are left out, as SurroundOcc's script starts at the
first keyframe: the devkit has no earlier annotations to interpolate from there, and a moving object's
points outside its box would be taken for static scene.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from tacocc.errors import DataError
from tacocc.geometry import pose_matrix
from tacocc.occupancy import label_path

from ..nuscenes_reader import LIDAR, CameraRef, camera_refs
from .boxes import SceneAnnotations
from .classmap import category_class, lidarseg_lut

VISIBILITY_SUFFIX = ".visibility.npz"


@dataclass(frozen=True)
class LidarFrame:
    """One LIDAR_TOP file of a scene."""

    path: str
    token: str  # sample_data token
    timestamp: int
    sample_index: int  # the sample it belongs to within the scene (a sweep: the next keyframe's)
    sample_token: str
    is_key_frame: bool
    sensor_to_ego: np.ndarray  # (4, 4)
    ego_to_global: np.ndarray  # (4, 4)
    lidarseg_path: str = ""  # keyframes: nuScenes-lidarseg labels ("" where none is listed)


@dataclass(frozen=True)
class KeyframeOutput:
    """Where one keyframe's labels go, and what its visibility masks need."""

    sample_token: str
    frame: int  # index into SceneTask.frames
    label_path: str
    visibility_path: str
    cameras: Tuple[CameraRef, ...] = ()


@dataclass(frozen=True)
class SceneTask:
    name: str
    token: str
    split: str
    frames: Tuple[LidarFrame, ...]
    keyframes: Tuple[KeyframeOutput, ...]
    annotations: SceneAnnotations
    lidarseg_lut: np.ndarray  # (256,) lidarseg index -> occupancy class, 255 for unknown indices


def read_lidarseg_table(dataroot: Path, version: str) -> Dict[str, str]:
    """{sample_data token: lidarseg file path} from ``<version>/lidarseg.json``; a DataError naming the
    table when it is missing (nuScenes-lidarseg is a separate download) or malformed."""
    path = Path(dataroot) / version / "lidarseg.json"
    if not path.is_file():
        raise DataError(
            path,
            "no nuScenes-lidarseg table: the labels need per-point semantics of the keyframes "
            "(unpack nuScenes-lidarseg into the dataroot)",
        )
    try:
        rows = json.loads(path.read_text())
        return {r["sample_data_token"]: str(Path(dataroot) / r["filename"]) for r in rows}
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(path, f"malformed lidarseg table ({type(exc).__name__}: {exc})") from None


def missing_lidarseg_files(lidarseg: Dict[str, str]) -> List[str]:
    return sorted(p for p in lidarseg.values() if not Path(p).is_file())


def open_tables(dataroot: Path, version: str, without_lidarseg: bool = False):
    """A devkit `NuScenes`. ``without_lidarseg``: load the 13 tables only, from a folder of links beside
    them, because the devkit refuses a dataroot where a lidarseg file is missing (it counts them)."""
    from ..nuscenes_reader import open_nuscenes

    if not without_lidarseg:
        return open_nuscenes(dataroot, version)
    from nuscenes.nuscenes import NuScenes

    table_root = Path(dataroot) / version
    with tempfile.TemporaryDirectory(prefix="tacocc-tables-") as view:
        for table in table_root.glob("*.json"):
            if table.name not in ("lidarseg.json", "panoptic.json"):
                (Path(view) / table.name).symlink_to(table.resolve())
        try:
            nusc = NuScenes(version=str(Path(view).resolve()), dataroot=str(dataroot), verbose=False)
        except (AssertionError, FileNotFoundError, KeyError, json.JSONDecodeError) as exc:
            raise DataError(
                table_root, f"nuscenes-devkit could not load the tables ({type(exc).__name__}: {exc})"
            ) from None
    nusc.version = version  # the tables are in memory; paths in messages name the real folder
    return nusc


def build_scene_tasks(
    nusc,
    splits: Dict[str, List[str]],
    wanted_splits: Optional[Sequence[str]],
    wanted_scenes: Optional[Sequence[str]],
    occ_root: Path,
    lidarseg: Dict[str, str],
    index_to_name: Dict[int, str],
    with_cameras: bool,
) -> List[SceneTask]:
    """Work items for the scenes of the wanted splits (all by default), in split order, optionally only
    the scenes named in ``wanted_scenes``; unknown split or scene names are DataErrors."""
    table = Path(nusc.dataroot) / nusc.version / "splits.json"
    names = list(wanted_splits) if wanted_splits else list(splits)
    by_name = {s["name"]: s for s in nusc.scene}
    chosen: List[Tuple[str, str]] = []
    for split in names:
        if split not in splits:
            raise DataError(table, f"no split {split!r} (has: {', '.join(splits)})")
        for scene in splits[split]:
            if scene not in by_name:
                raise DataError(table, f"split {split!r} lists unknown scene {scene!r}")
            if scene not in (c[0] for c in chosen):
                chosen.append((scene, split))
    if wanted_scenes:
        unknown = [s for s in wanted_scenes if s not in dict(chosen)]
        if unknown:
            raise DataError(table, f"--scenes {unknown[0]!r} is not in the chosen splits")
        chosen = [c for c in chosen if c[0] in set(wanted_scenes)]
    lut = lidarseg_lut(index_to_name)
    return [_scene_task(nusc, by_name[name], split, occ_root, lidarseg, lut, with_cameras) for name, split in chosen]


def _scene_task(
    nusc, scene: dict, split: str, occ_root: Path, lidarseg: Dict[str, str], lut: np.ndarray, with_cameras: bool
) -> SceneTask:
    samples = []
    token = scene["first_sample_token"]
    while token:
        samples.append(nusc.get("sample", token))
        token = samples[-1]["next"]
    sample_index = {s["token"]: k for k, s in enumerate(samples)}
    first = nusc.get("sample_data", samples[0]["data"][LIDAR])
    last_time = samples[-1]["timestamp"]
    frames: List[LidarFrame] = []
    keyframes: List[KeyframeOutput] = []
    sd = first
    while True:
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        key = bool(sd["is_key_frame"])
        frames.append(
            LidarFrame(
                str(Path(nusc.dataroot) / sd["filename"]),
                sd["token"],
                int(sd["timestamp"]),
                sample_index[sd["sample_token"]],
                sd["sample_token"],
                key,
                pose_matrix(cs),
                pose_matrix(ep),
                lidarseg.get(sd["token"], "") if key else "",
            )
        )
        if key:
            sample = samples[sample_index[sd["sample_token"]]]
            out = label_path(occ_root, sd["filename"])
            keyframes.append(
                KeyframeOutput(
                    sample["token"],
                    len(frames) - 1,
                    str(out),
                    str(out.with_name(out.name[: -len(".npy")] + VISIBILITY_SUFFIX)),
                    camera_refs(nusc, sample) if with_cameras else (),
                )
            )
        if not sd["next"] or sd["timestamp"] >= last_time:
            break
        sd = nusc.get("sample_data", sd["next"])
    return SceneTask(
        scene["name"], scene["token"], split, tuple(frames), tuple(keyframes), _annotations(nusc, samples), lut
    )


def _annotations(nusc, samples: List[dict]) -> SceneAnnotations:
    instances: Dict[str, int] = {}
    classes: List[int] = []
    rows = []
    for k, sample in enumerate(samples):
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            if ann["instance_token"] not in instances:
                instances[ann["instance_token"]] = len(instances)
                classes.append(category_class(ann["category_name"]))
            rows.append((k, instances[ann["instance_token"]], ann["translation"], ann["size"], ann["rotation"]))
    return SceneAnnotations(
        np.array([s["timestamp"] for s in samples], np.int64),
        np.array([r[0] for r in rows], np.int64),
        np.array([r[1] for r in rows], np.int64),
        np.array([r[2] for r in rows], np.float64).reshape(-1, 3),
        np.array([r[3] for r in rows], np.float64).reshape(-1, 3),
        np.array([r[4] for r in rows], np.float64).reshape(-1, 4),
        np.array(classes, np.uint8),
        tuple(instances),
    )
