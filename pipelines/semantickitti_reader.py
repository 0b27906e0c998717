"""Reading a SemanticKITTI SSC root into the same picklable work items as the nuScenes reader.

A frame is prepped when its sequence has ``voxels/NNNNNN.bin`` or ``.label`` (every 5th scan in the
official data). The velodyne frame is used as the "ego" frame (``sensor_to_ego`` = identity), so the
ego pose of scan i is the velodyne pose ``inv(Tr) @ pose_i @ Tr`` (``poses.txt`` holds camera-0 poses);
the camera is ``image_2`` with ``K`` and ``lidar_to_camera`` from ``P2`` and ``Tr``
(`tacocc.semantickitti.velodyne_to_camera2`). Previous scans (``nsweeps`` > 1) are the scans before the
frame, newest first, compensated with those poses; timestamps come from ``times.txt`` (10 Hz when absent).
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from tacocc import semantickitti as kitti
from tacocc.errors import DataError
from tacocc.geometry import invert_transform

from .nuscenes_reader import CameraRef, SampleTask, SweepRef

CAMERA = "image_2"
SCAN_INTERVAL_US = 100_000  # the HDL-64E turns at 10 Hz


def read_split_file(path: Optional[Path]) -> Dict[str, List[str]]:
    """The split file (or the SSC benchmark's split): `tacocc.semantickitti.read_splits`."""
    return kitti.read_splits(path)


def _frames(seq_dir: Path) -> List[int]:
    vox = seq_dir / "voxels"
    if not vox.is_dir():
        raise DataError(
            vox, "no voxels/ folder: SemanticKITTI SSC needs the voxel data (voxels/*.bin, *.label, *.invalid)"
        )
    ids = {int(p.stem) for p in vox.iterdir() if p.suffix in (".bin", ".label") and p.stem.isdigit()}
    return sorted(ids)


def _timestamps(seq_dir: Path, count: int) -> np.ndarray:
    """(count,) int64 microseconds since the first scan."""
    path = seq_dir / "times.txt"
    if not path.is_file():
        return np.arange(count, dtype=np.int64) * SCAN_INTERVAL_US
    try:
        t = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as exc:
        raise DataError(path, f"cannot parse times ({exc})") from None
    if len(t) < count:
        raise DataError(path, f"{len(t)} times for {count} scans")
    return np.round(t[:count] * 1e6).astype(np.int64)


def sequence_tasks(root: Path, sequence: str, split: str, nsweeps: int) -> List[SampleTask]:
    """Work items for the voxel frames of one sequence, in scan order."""
    seq_dir = Path(root) / "sequences" / sequence
    if not seq_dir.is_dir():
        raise DataError(seq_dir, f"sequence {sequence} not found under {Path(root) / 'sequences'}")
    frames = _frames(seq_dir)
    calib = kitti.read_calib(seq_dir / "calib.txt")
    K, lidar_to_cam = kitti.velodyne_to_camera2(calib)
    cam_to_lidar = invert_transform(lidar_to_cam)
    last = frames[-1] if frames else -1
    pose_path = seq_dir / "poses.txt"
    if pose_path.is_file():
        poses = kitti.read_poses(pose_path)
        if len(poses) <= last:
            raise DataError(pose_path, f"{len(poses)} poses, but voxels/ has frame {last:06d}")
        Tr = calib["Tr"]
        velo_poses = invert_transform(Tr) @ poses @ Tr  # (N, 4, 4) velodyne of scan i -> velodyne of scan 0
    elif nsweeps > 1:
        raise DataError(pose_path, "missing: aggregating previous scans (--sweeps > 1) needs the poses")
    else:
        velo_poses = np.tile(np.eye(4), (last + 1, 1, 1))
    times = _timestamps(seq_dir, last + 1)
    identity = np.eye(4)
    tasks = []
    for f in frames:
        token = kitti.frame_token(sequence, f)
        sweeps = [
            SweepRef(str(seq_dir / "velodyne" / f"{s:06d}.bin"), int(times[s]), identity, velo_poses[s])
            for s in range(f, max(-1, f - nsweeps), -1)
        ]
        camera = CameraRef(
            CAMERA, str(seq_dir / CAMERA / f"{f:06d}.png"), int(times[f]), K, 0, 0, cam_to_lidar, velo_poses[f]
        )
        label = seq_dir / "voxels" / f"{f:06d}.label"
        has_label = label.is_file()
        tasks.append(
            SampleTask(
                token,
                f"semantickitti-{sequence}",
                sequence,
                split,
                int(times[f]),
                sweeps,
                [camera],
                str(label) if has_label else "",
                str(seq_dir / "voxels" / f"{f:06d}.invalid") if has_label else "",
            )
        )
    return tasks


def build_kitti_tasks(
    root: Path,
    splits: Dict[str, Sequence[str]],
    wanted_splits: Optional[Sequence[str]],
    sequences: Optional[Sequence[str]],
    nsweeps: int,
) -> List[SampleTask]:
    """Work items for the wanted splits (default: all) and, if given, only these sequences, in a fixed order:
    split as listed, sequence as listed, scans in order. A sequence in no split is an error."""
    names = list(wanted_splits) if wanted_splits else list(splits)
    for name in names:
        if name not in splits:
            raise DataError(None, f"no split {name!r} (has: {', '.join(splits)})")
    split_of = {}
    for name in names:
        for seq in splits[name]:
            split_of.setdefault(seq, name)
    if sequences:
        unknown = [s for s in sequences if s not in split_of]
        if unknown:
            raise DataError(None, f"sequences {unknown} are in none of the splits {', '.join(names)}")
    chosen = list(dict.fromkeys(sequences)) if sequences else list(split_of)
    root = Path(root)
    tasks: List[SampleTask] = []
    for seq in chosen:
        if not (root / "sequences" / seq).is_dir() and not sequences:
            continue  # the default split names sequences a partial download may lack
        tasks += sequence_tasks(root, seq, split_of[seq], nsweeps)
    if not tasks:
        raise DataError(root / "sequences", "no SemanticKITTI frames with voxel data found for the chosen splits")
    return tasks
