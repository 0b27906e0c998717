"""What the generator recorded, in nuScenes terms, before it becomes the 13 JSON tables.

The writer (``write.py``) fills these; ``tables.py`` turns them into tables with
consistent tokens. Everything is in nuScenes conventions: metres, microsecond timestamps, quaternions
(w, x, y, z), global frame for ego poses and boxes, ego frame for sensor calibrations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

Vec3 = Tuple[float, float, float]
Quat = Tuple[float, float, float, float]  # w, x, y, z


@dataclass
class SensorCalibration:
    """One sensor of the rig: a ``sensor`` row and a ``calibrated_sensor`` row (sensor -> ego)."""

    channel: str  # "LIDAR_TOP", "CAM_FRONT", ...
    modality: str  # "lidar" or "camera"
    translation: Vec3
    rotation: Quat
    camera_intrinsic: Optional[List[List[float]]] = None  # 3x3 at the written image size; None for lidar


@dataclass
class SampleDataRecord:
    """One file of one channel: a keyframe or a sweep."""

    channel: str
    timestamp: int  # microseconds
    filename: str  # relative to the dataroot: samples/CAM_FRONT/<name>.jpg or sweeps/LIDAR_TOP/<name>.pcd.bin
    is_key_frame: bool
    ego_translation: Vec3  # ego pose at this file's timestamp, in the global frame
    ego_rotation: Quat
    width: int = 0  # images only
    height: int = 0

    @property
    def fileformat(self) -> str:
        return "jpg" if self.filename.endswith(".jpg") else "pcd"


@dataclass
class BoxRecord:
    """One agent's 3D box at one keyframe (a ``sample_annotation``)."""

    instance_id: str  # unique within the scene; the same agent keeps its id across keyframes
    category: str  # nuScenes category name, e.g. "vehicle.car", "human.pedestrian.adult"
    translation: Vec3  # box centre, global frame
    size: Vec3  # width, length, height (nuScenes order: w along the box's y, l along its x)
    rotation: Quat
    num_lidar_pts: int = 0
    attribute: Optional[str] = None  # e.g. "vehicle.moving", "pedestrian.standing"; None for none
    visibility: str = "4"  # nuScenes visibility token "1".."4"


@dataclass
class SampleRecord:
    """One keyframe: one key file per channel and the boxes annotated at its timestamp."""

    timestamp: int
    key_data: Dict[str, SampleDataRecord]  # channel -> its keyframe file
    boxes: List[BoxRecord] = field(default_factory=list)


@dataclass
class SceneRecord:
    """One scene (one log): keyframes in time order and, per channel, the sweeps between them."""

    name: str  # e.g. "scene-0001"
    description: str
    location: str  # a map location name, e.g. "synth-town"
    date_captured: str  # "YYYY-MM-DD"
    vehicle: str
    samples: List[SampleRecord]
    sweeps: Dict[str, List[SampleDataRecord]] = field(default_factory=dict)  # channel -> non-key files

    def channels(self) -> Sequence[str]:
        return sorted(self.samples[0].key_data) if self.samples else []


@dataclass
class MapRecord:
    """The map: a semantic prior mask PNG covering all logs of a location."""

    location: str
    filename: str  # relative to the dataroot: maps/<name>.png (written by the generator)
    category: str = "semantic_prior"
