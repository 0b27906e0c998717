"""Scene records -> the 13 nuScenes v1.0 JSON tables (+ ``splits.json``) that nuscenes-devkit loads.

Everything is checked before anything is written, so bad records fail with a one-line
:class:`tacocc.errors.DataError` naming the scene, sample or file, and leave no tables behind. Tokens
come from :func:`make_token` (a hash of the seed and what the row is), and the JSON is written with
sorted keys and a fixed indent, so the same records and seed give the same bytes.

What the devkit relies on, and this module enforces (see also :func:`sample_data_filename`):

- file names ``samples/<CHANNEL>/<log>__<CHANNEL>__<timestamp>.<ext>`` for keyframes and ``sweeps/...``
  for sweeps (``ext``: ``jpg`` camera, ``pcd.bin`` lidar, ``pcd`` radar); the ``<log>`` part becomes the
  ``log.logfile``, one log per distinct name (scenes sharing a log must agree on vehicle, date, location);
- every sample has a key file for every sensor channel; per channel, keyframes and sweeps are chained
  by ``prev``/``next`` in time order within a scene, and a sweep belongs to the next keyframe's sample
  (the last sample for sweeps after the last keyframe);
- one ``calibrated_sensor`` per sensor, shared by all scenes; one ``ego_pose`` per sample_data, with the
  same token;
- a lidar file is 5 float32 columns (x, y, z, intensity, ring): its size must be a multiple of 20 bytes.

Splits: the devkit hard-codes the real nuScenes scenes for its split names (``train``, ``val``, ...), so
``nuscenes.utils.splits.get_scenes_of_split("train", nusc)`` ignores ``splits.json``; read ours with
``get_scenes_of_custom_split`` or pick split names the devkit does not define.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import re
from datetime import datetime
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np

from tacocc.errors import DataError
from tacocc.io import write_bytes_atomic, write_text_atomic

from . import vocab
from .records import BoxRecord, MapRecord, SampleDataRecord, SceneRecord, SensorCalibration

TABLES: Tuple[str, ...] = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
EXTENSIONS: Dict[str, str] = {"camera": "jpg", "lidar": "pcd.bin", "radar": "pcd"}
LIDAR_POINT_BYTES = 5 * 4  # the devkit reshapes a .pcd.bin to (-1, 5) float32
_FILENAME = re.compile(r"^(samples|sweeps)/([A-Z0-9_]+)/([^/]+?)__([A-Z0-9_]+)__(\d+)\.(jpg|pcd\.bin|pcd)$")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

Rows = List[Dict[str, object]]


def make_token(*parts: object) -> str:
    """32 hex characters from sha256 of the parts (str, int, float or bool; ``1`` and ``"1"`` differ)."""
    canonical = []
    for part in parts:
        if isinstance(part, (bool, np.bool_)):
            canonical.append(bool(part))
        elif isinstance(part, numbers.Integral):
            canonical.append(int(part))
        elif isinstance(part, numbers.Real):
            canonical.append(float(part))
        elif isinstance(part, str):
            canonical.append(part)
        else:
            raise TypeError(f"make_token: parts must be str, int, float or bool, got {type(part).__name__}")
    blob = json.dumps(canonical, separators=(",", ":"))
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:32]


def sample_data_filename(logfile: str, channel: str, modality: str, timestamp: int, is_key_frame: bool) -> str:
    """The nuScenes file name of one sensor file, relative to the dataroot, e.g.
    ``samples/LIDAR_TOP/<logfile>__LIDAR_TOP__1533151603547590.pcd.bin``."""
    if not logfile or "/" in logfile or "__" in logfile:
        raise ValueError(f"logfile must be non-empty without '/' or '__', got {logfile!r}")
    folder = "samples" if is_key_frame else "sweeps"
    return f"{folder}/{channel}/{logfile}__{channel}__{int(timestamp)}.{EXTENSIONS[modality]}"


def write_tables(
    dataroot: Path,
    version: str,
    scenes: Sequence[SceneRecord],
    sensors: Sequence[SensorCalibration],
    maps: Sequence[MapRecord],
    splits: Mapping[str, Sequence[str]],
    seed: int = 0,
    check_files: bool = True,
) -> Dict[str, int]:
    """Write ``<dataroot>/<version>/<table>.json`` for the 13 tables and ``splits.json``; return the row
    count per table. ``check_files`` also checks that every sensor file exists (and that lidar files
    are 5 float32 columns); a missing map mask PNG is written as an empty (all 0) mask."""
    dataroot = Path(dataroot)
    if not isinstance(version, str) or not version or version in (".", "..") or re.search(r"[/\\]", version):
        raise DataError("version", f"must be a plain folder name, got {version!r}")
    modality = _check_sensors(sensors)
    tables: Dict[str, Rows] = {name: [] for name in TABLES}
    tables["category"] = [
        {"token": make_token("category", name), "name": name, "description": text, "index": index}
        for index, name, text in vocab.CATEGORIES
    ]
    tables["attribute"] = [
        {"token": make_token("attribute", name), "name": name, "description": text} for name, text in vocab.ATTRIBUTES
    ]
    tables["visibility"] = [
        {"token": token, "level": level, "description": text} for token, level, text in vocab.VISIBILITIES
    ]
    for s in sensors:
        sensor_token = make_token("sensor", s.channel)
        tables["sensor"].append({"token": sensor_token, "channel": s.channel, "modality": s.modality})
        tables["calibrated_sensor"].append(
            {
                "token": make_token(seed, "calibrated_sensor", s.channel),
                "sensor_token": sensor_token,
                "translation": _vec(s.translation),
                "rotation": _vec(s.rotation),
                "camera_intrinsic": [] if s.camera_intrinsic is None else [_vec(r) for r in s.camera_intrinsic],
            }
        )

    if not scenes:
        raise DataError("scenes", "no scenes given")
    logs: Dict[str, Dict[str, object]] = {}
    names = set()
    for i, scene in enumerate(scenes):
        where = f"scenes[{i}] ({getattr(scene, 'name', '?')})"
        if not isinstance(scene.name, str) or not scene.name or scene.name in names:
            raise DataError(where, f"scene name must be non-empty and unique, got {scene.name!r}")
        names.add(scene.name)
        logfile = _add_scene(tables, scene, where, sensors, modality, seed)
        log = {
            "token": make_token(seed, "log", logfile),
            "logfile": logfile,
            "vehicle": scene.vehicle,
            "date_captured": scene.date_captured,
            "location": scene.location,
        }
        if logfile in logs and logs[logfile] != log:
            raise DataError(
                where, f"shares log {logfile!r} with another scene but not its vehicle, date_captured and location"
            )
        logs[logfile] = log
        tables["scene"][-1]["log_token"] = log["token"]
    tables["log"] = list(logs.values())
    tables["map"] = _map_rows(maps, tables["log"], seed)
    split_doc = _check_splits(splits, names)
    if check_files:
        lidar = {make_token(seed, "calibrated_sensor", c) for c, m in modality.items() if m == "lidar"}
        _check_sensor_files(dataroot, tables["sample_data"], lidar)

    for record in maps:
        mask = dataroot / record.filename
        if not mask.exists():
            _, png = cv2.imencode(".png", np.zeros((100, 100), dtype=np.uint8))
            write_bytes_atomic(mask, png.tobytes())
        elif _head(mask, len(_PNG_MAGIC)) != _PNG_MAGIC:
            raise DataError(mask, "map mask is not a PNG file")
    table_dir = dataroot / version
    for name in TABLES:
        write_text_atomic(table_dir / f"{name}.json", _dumps(tables[name]))
    write_text_atomic(table_dir / "splits.json", _dumps(split_doc))
    return {name: len(tables[name]) for name in TABLES}


def _add_scene(
    tables: Dict[str, Rows],
    scene: SceneRecord,
    where: str,
    sensors: Sequence[SensorCalibration],
    modality: Dict[str, str],
    seed: int,
) -> str:
    """Append one scene's scene/sample/sample_data/ego_pose/instance/sample_annotation rows; return its
    log name (parsed from the file names)."""
    if not scene.samples:
        raise DataError(where, "scene has no samples")
    for text, what in ((scene.location, "location"), (scene.vehicle, "vehicle"), (scene.description, "description")):
        if not isinstance(text, str) or (what != "description" and not text):
            raise DataError(where, f"{what} must be a non-empty string, got {text!r}")
    try:
        datetime.strptime(scene.date_captured, "%Y-%m-%d")
    except (TypeError, ValueError):
        raise DataError(where, f"date_captured must be YYYY-MM-DD, got {scene.date_captured!r}") from None
    times = [_timestamp(f"{where} sample {k}", s.timestamp) for k, s in enumerate(scene.samples)]
    for k in range(1, len(times)):
        if times[k] <= times[k - 1]:
            raise DataError(
                where,
                f"sample timestamps not increasing: sample {k} at {times[k]} after sample {k - 1} at {times[k - 1]}",
            )
    sample_tokens = [make_token(seed, "sample", scene.name, t) for t in times]
    scene_token = make_token(seed, "scene", scene.name)
    extra = sorted(set(scene.sweeps) - set(modality))
    if extra:
        raise DataError(where, f"sweeps for channel {extra[0]} which is not among the sensors")

    for k, sample in enumerate(scene.samples):
        extra = sorted(set(sample.key_data) - set(modality))
        if extra:
            raise DataError(where, f"sample {k} has a key file for channel {extra[0]} which is not a sensor")

    logfiles = set()
    for s in sensors:
        channel = s.channel
        files: List[Tuple[SampleDataRecord, Optional[int]]] = []
        for k, sample in enumerate(scene.samples):
            if channel not in sample.key_data:
                raise DataError(where, f"sample {k} (timestamp {times[k]}) has no key file for channel {channel}")
            files.append((sample.key_data[channel], k))
        files += [(rec, None) for rec in scene.sweeps.get(channel, [])]
        for rec, k in files:
            what = f"{where} {channel} {'key file of sample %d' % k if k is not None else 'sweep'}"
            logfiles.add(_check_file(what, rec, channel, s, k is not None))
        files.sort(key=lambda item: item[0].timestamp)
        keys = [k for _, k in files if k is not None]
        for a, b in zip(files, files[1:]):
            if a[0].timestamp == b[0].timestamp:
                raise DataError(where, f"two {channel} files at timestamp {a[0].timestamp}")
        if keys != sorted(keys):
            raise DataError(where, f"{channel} key file timestamps are not in sample order")
        tokens = [make_token(seed, "sample_data", scene.name, channel, rec.timestamp) for rec, _ in files]
        owners, next_key = [], len(times) - 1  # sweeps after the last keyframe belong to the last sample
        for _, k in reversed(files):  # a sweep belongs to the next keyframe's sample: walk backwards
            next_key = k if k is not None else next_key
            owners.append(next_key)
        owners.reverse()
        for j, ((rec, k), token) in enumerate(zip(files, tokens)):
            tables["sample_data"].append(
                {
                    "token": token,
                    "sample_token": sample_tokens[owners[j]],
                    "ego_pose_token": token,
                    "calibrated_sensor_token": make_token(seed, "calibrated_sensor", channel),
                    "timestamp": int(rec.timestamp),
                    "fileformat": rec.fileformat,
                    "is_key_frame": k is not None,
                    "height": int(rec.height),
                    "width": int(rec.width),
                    "filename": rec.filename,
                    "prev": tokens[j - 1] if j > 0 else "",
                    "next": tokens[j + 1] if j + 1 < len(files) else "",
                }
            )
            tables["ego_pose"].append(
                {
                    "token": token,
                    "timestamp": int(rec.timestamp),
                    "translation": _vec(rec.ego_translation),
                    "rotation": _vec(rec.ego_rotation),
                }
            )
    if len(logfiles) != 1:
        raise DataError(where, f"files name more than one log: {', '.join(sorted(logfiles))}")

    for k, token in enumerate(sample_tokens):
        tables["sample"].append(
            {
                "token": token,
                "timestamp": times[k],
                "scene_token": scene_token,
                "prev": sample_tokens[k - 1] if k > 0 else "",
                "next": sample_tokens[k + 1] if k + 1 < len(times) else "",
            }
        )
    tables["scene"].append(
        {
            "token": scene_token,
            "name": scene.name,
            "description": scene.description,
            "nbr_samples": len(times),
            "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1],
        }
    )
    _add_annotations(tables, scene, where, sample_tokens, seed)
    return logfiles.pop()


def _add_annotations(
    tables: Dict[str, Rows], scene: SceneRecord, where: str, sample_tokens: List[str], seed: int
) -> None:
    """Instances (one per instance_id in the scene) and their annotations, chained over keyframes."""
    tracks: Dict[str, List[Tuple[int, BoxRecord]]] = {}
    for k, sample in enumerate(scene.samples):
        for b, box in enumerate(sample.boxes):
            what = f"{where} sample {k} box {b} ({getattr(box, 'instance_id', '?')})"
            _check_box(what, box)
            track = tracks.setdefault(box.instance_id, [])
            if track and track[-1][0] == k:
                raise DataError(what, "instance_id appears twice in one sample")
            if track and track[0][1].category != box.category:
                raise DataError(what, f"category {box.category!r} differs from the instance's {track[0][1].category!r}")
            track.append((k, box))
    for instance_id, track in tracks.items():
        instance_token = make_token(seed, "instance", scene.name, instance_id)
        tokens = [make_token(seed, "sample_annotation", scene.name, instance_id, k) for k, _ in track]
        for j, (k, box) in enumerate(track):
            tables["sample_annotation"].append(
                {
                    "token": tokens[j],
                    "sample_token": sample_tokens[k],
                    "instance_token": instance_token,
                    "visibility_token": box.visibility,
                    "attribute_tokens": [] if box.attribute is None else [make_token("attribute", box.attribute)],
                    "translation": _vec(box.translation),
                    "size": _vec(box.size),
                    "rotation": _vec(box.rotation),
                    "prev": tokens[j - 1] if j > 0 else "",
                    "next": tokens[j + 1] if j + 1 < len(track) else "",
                    "num_lidar_pts": int(box.num_lidar_pts),
                    "num_radar_pts": 0,
                }
            )
        tables["instance"].append(
            {
                "token": instance_token,
                "category_token": make_token("category", track[0][1].category),
                "nbr_annotations": len(track),
                "first_annotation_token": tokens[0],
                "last_annotation_token": tokens[-1],
            }
        )


def _check_sensors(sensors: Sequence[SensorCalibration]) -> Dict[str, str]:
    """Check the rig; return channel -> modality."""
    if not sensors:
        raise DataError("sensors", "no sensors given")
    modality: Dict[str, str] = {}
    for i, s in enumerate(sensors):
        where = f"sensors[{i}] ({s.channel})"
        if not isinstance(s.channel, str) or not re.fullmatch(r"[A-Z0-9_]+", s.channel) or s.channel in modality:
            raise DataError(where, "channel must be unique and upper-case like LIDAR_TOP")
        if s.modality not in EXTENSIONS:
            raise DataError(where, f"modality must be one of {', '.join(EXTENSIONS)}, got {s.modality!r}")
        _check_vec(where, "translation", s.translation, 3)
        _check_quat(where, "rotation", s.rotation)
        if s.modality == "camera":
            K = np.asarray(s.camera_intrinsic if s.camera_intrinsic is not None else [], dtype=np.float64)
            if (
                K.shape != (3, 3)
                or not np.isfinite(K).all()
                or K[0, 0] <= 0
                or K[1, 1] <= 0
                or not np.allclose(K[2], [0, 0, 1])
            ):
                raise DataError(where, "camera_intrinsic must be a 3x3 [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
        elif s.camera_intrinsic is not None:
            raise DataError(where, f"a {s.modality} sensor has no camera_intrinsic (use None)")
        modality[s.channel] = s.modality
    return modality


def _check_file(where: str, rec: SampleDataRecord, channel: str, sensor: SensorCalibration, key: bool) -> str:
    """Check one sensor file record; return the log name in its file name."""
    if rec.channel != channel:
        raise DataError(where, f"record says channel {rec.channel!r}")
    if bool(rec.is_key_frame) != key:
        raise DataError(where, f"is_key_frame is {rec.is_key_frame} for a {'key file' if key else 'sweep'}")
    ts = _timestamp(where, rec.timestamp)
    m = _FILENAME.match(rec.filename) if isinstance(rec.filename, str) else None
    expected = sample_data_filename("<log>", channel, sensor.modality, ts, key)
    if (
        m is None
        or m.group(1) != ("samples" if key else "sweeps")
        or m.group(2) != channel
        or m.group(4) != channel
        or int(m.group(5)) != ts
        or m.group(6) != EXTENSIONS[sensor.modality]
    ):
        raise DataError(where, f"filename {rec.filename!r} is not like {expected!r}")
    _check_vec(where, "ego_translation", rec.ego_translation, 3)
    _check_quat(where, "ego_rotation", rec.ego_rotation)
    if sensor.modality == "camera":
        if not (_is_int(rec.width) and _is_int(rec.height) and rec.width > 0 and rec.height > 0):
            raise DataError(where, f"an image needs width and height > 0, got {rec.width}x{rec.height}")
        cx, cy = sensor.camera_intrinsic[0][2], sensor.camera_intrinsic[1][2]
        if not (0 < cx < rec.width and 0 < cy < rec.height):
            raise DataError(where, f"principal point ({cx}, {cy}) lies outside the {rec.width}x{rec.height} image")
    elif rec.width != 0 or rec.height != 0:
        raise DataError(where, f"a {sensor.modality} file has width = height = 0, got {rec.width}x{rec.height}")
    return m.group(3)


def _check_box(where: str, box: BoxRecord) -> None:
    if not isinstance(box.instance_id, str) or not box.instance_id:
        raise DataError(where, "instance_id must be a non-empty string")
    if box.category not in vocab.BOX_CATEGORIES:
        kind = "has no boxes in nuScenes" if box.category in vocab.CATEGORY_INDEX else "is not a nuScenes category"
        raise DataError(where, f"category {box.category!r} {kind}; use one of {', '.join(vocab.BOX_CATEGORIES)}")
    _check_vec(where, "translation", box.translation, 3)
    _check_vec(where, "size", box.size, 3)
    if min(box.size) <= 0:
        raise DataError(where, f"size must be positive, got {tuple(box.size)}")
    _check_quat(where, "rotation", box.rotation)
    if not _is_int(box.num_lidar_pts) or box.num_lidar_pts < 0:
        raise DataError(where, f"num_lidar_pts must be an integer >= 0, got {box.num_lidar_pts!r}")
    if box.attribute is not None:
        family = vocab.attribute_family(box.category)
        if box.attribute not in vocab.ATTRIBUTE_NAMES or box.attribute.split(".")[0] != family:
            allowed = [a for a in vocab.ATTRIBUTE_NAMES if a.split(".")[0] == family] or ["None"]
            raise DataError(
                where, f"attribute {box.attribute!r} does not apply to {box.category}; use one of {', '.join(allowed)}"
            )
    if box.visibility not in vocab.VISIBILITY_TOKENS:
        raise DataError(where, f"visibility must be one of '1'..'4', got {box.visibility!r}")


def _map_rows(maps: Sequence[MapRecord], logs: Rows, seed: int) -> Rows:
    rows: Rows = []
    for i, record in enumerate(maps):
        where = f"maps[{i}] ({record.location})"
        same = [row for row in rows if row["location"] == record.location]
        if same and (same[0]["filename"], same[0]["category"]) == (record.filename, record.category):
            continue  # the same map listed once per scene
        if same:
            raise DataError(where, "two different maps for one location")
        name = record.filename if isinstance(record.filename, str) else ""
        if not re.fullmatch(r"maps/[^/\\]+\.png", name):
            raise DataError(where, f"filename must be like 'maps/<name>.png', got {record.filename!r}")
        rows.append(
            {
                "token": make_token(seed, "map", record.location),
                "category": record.category,
                "filename": name,
                "location": record.location,
                "log_tokens": [log["token"] for log in logs if log["location"] == record.location],
            }
        )
    for log in logs:
        if not any(row["location"] == log["location"] for row in rows):
            raise DataError("maps", f"no map for location {log['location']!r} (log {log['logfile']})")
    for row in rows:
        del row["location"]  # nuScenes' map table links logs, not locations
    return rows


def _check_splits(splits: Mapping[str, Sequence[str]], names: set) -> Dict[str, List[str]]:
    out: Dict[str, List[str]] = {}
    for split, members in splits.items():
        if not isinstance(split, str) or not split:
            raise DataError("splits", f"split names must be non-empty strings, got {split!r}")
        if isinstance(members, str):
            raise DataError("splits", f"split {split!r} must be a list of scene names, got a string")
        members = list(members)
        for name in members:
            if name not in names:
                raise DataError("splits", f"split {split!r} names unknown scene {name!r}")
        if len(set(members)) != len(members):
            raise DataError("splits", f"split {split!r} lists a scene twice")
        out[split] = members
    return out


def _check_sensor_files(dataroot: Path, sample_data: Rows, lidar_calibrations: set) -> None:
    for row in sample_data:
        path = dataroot / str(row["filename"])
        if not path.is_file():
            raise DataError(path, "sensor file does not exist")
        if row["calibrated_sensor_token"] in lidar_calibrations:
            size = path.stat().st_size
            if size == 0 or size % LIDAR_POINT_BYTES:
                raise DataError(path, f"{size} bytes is not N x 5 float32 (x, y, z, intensity, ring)")


def _head(path: Path, n: int) -> bytes:
    with open(path, "rb") as f:
        return f.read(n)


def _timestamp(where: str, value: object) -> int:
    if not _is_int(value) or value <= 0:
        raise DataError(where, f"timestamp must be a positive integer (microseconds), got {value!r}")
    return int(value)


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _check_vec(where: str, what: str, value: object, n: int) -> None:
    try:
        v = [float(x) for x in value]
    except (TypeError, ValueError):
        raise DataError(where, f"{what} must be {n} numbers, got {value!r}") from None
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise DataError(where, f"{what} must be {n} finite numbers, got {value!r}")


def _check_quat(where: str, what: str, value: object) -> None:
    _check_vec(where, what, value, 4)
    norm = math.sqrt(sum(float(x) ** 2 for x in value))
    if abs(norm - 1.0) > 1e-4:
        raise DataError(where, f"{what} must be a unit quaternion (w, x, y, z), got norm {norm:.6f}")


def _vec(values: Sequence[float]) -> List[float]:
    return [float(v) for v in values]


def _dumps(doc: object) -> str:
    return json.dumps(doc, indent=2, sort_keys=True, allow_nan=False) + "\n"
