"""Occ3D-nuScenes labels for the synthetic world (``tacocc-prep synth --occ3d``): the release's layout,
with semantics from the world and both visibility masks by ray casting in it.

Written under ``<out>/occ3d/``: ``gts/<scene name>/<sample token>/labels.npz`` (``semantics``,
``mask_lidar``, ``mask_camera``, uint8 200 x 200 x 16 on Occ3D's grid in the keyframe's ego frame) and
``annotations.json`` (``train_split``, ``val_split``, ``scene_infos``), as the release lays them out.

- ``semantics``: the world voxelized on Occ3D's grid by the same code as the SurroundOcc-style labels
  (surfaces sampled every 0.2 m, the ``--fill`` interiors), mapped to the challenge's indices (free 17;
  the world has nothing for "others", 0, so that class never occurs: undefined in every score).
- ``mask_lidar``: voxels that a lidar ray of the keyframe or of the sweeps before it (the sweeps the
  cache aggregates) passes through or ends in, traced exactly from each sweep's own sensor position to
  each of its real returns (not the injected spurious ones: the world knows which they are).
- ``mask_camera``: the voxels a camera sees at the keyframe: those holding a surface point that a
  pixel of one of the six images shows (the renderer's hit at the pixel centre), and those whose centre
  projects into an image no deeper than the surface seen at that pixel, plus half a voxel diagonal. The
  second is Occ3D's test (a ray from the camera to a voxel centre observes it unless an occupied voxel
  comes first) with the world's exact surfaces in place of voxelized ones; the first keeps every
  surface the cameras see, also where a grazing ray meets the road short of the voxel's centre. A
  centre in front of the sky is not observed (no surface ends its ray, as Occ3D's rays all end at
  occupied voxels).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np

from tacocc.geometry import invert_transform
from tacocc.grid import occ3d_grid
from tacocc.io import write_text_atomic
from tacocc.occ3d import ANNOTATIONS_FILE, FREE, labels_path, write_labels

from ..visibility import observed_voxels
from ..world import World
from .labels import LabelVoxelizer
from .records import SceneRecord, SensorCalibration

OCC3D_DIR = "occ3d"
MIN_DEPTH = 0.1  # metres in front of a camera for a voxel centre to project at all


class Occ3DLabeller:
    """One scene's Occ3D labels, keyframe by keyframe (see the module docstring)."""

    def __init__(self, world: World, fill: str) -> None:
        self.grid = occ3d_grid()
        self.voxelizer = LabelVoxelizer(world, self.grid, fill)

    def semantics(self, t: float, ego_to_global: np.ndarray) -> np.ndarray:
        """(200, 200, 16) uint8 in the challenge's indices (1..16 the classes, 17 free)."""
        labels = self.voxelizer.labels(t, ego_to_global)
        return np.where(labels == 0, np.uint8(FREE), labels).astype(np.uint8)

    def lidar_mask(self, ego_to_global: np.ndarray, sweeps: Sequence[Tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """``sweeps``: (lidar -> global (4, 4), returns (N, 3) in that lidar frame) of each sweep."""
        to_ego = invert_transform(ego_to_global)
        seen = np.zeros(self.grid.shape, bool)
        for lidar_to_global, returns in sweeps:
            T = to_ego @ lidar_to_global
            seen |= observed_voxels(T[:3, 3], returns @ T[:3, :3].T + T[:3, 3], self.grid)
        return seen

    def camera_mask(
        self, ego_to_global: np.ndarray, cameras: Sequence[Tuple[np.ndarray, np.ndarray, np.ndarray]]
    ) -> np.ndarray:
        """``cameras``: (camera -> global (4, 4), intrinsics (3, 3), z-depth of the surface seen at each
        pixel (H, W), 0 for sky) of each camera at the keyframe."""
        centres = self.grid.centers().reshape(-1, 3)
        margin = 0.5 * float(np.linalg.norm(self.grid.size))
        seen = np.zeros(len(centres), bool)
        for cam_to_global, K, depth in cameras:
            T = invert_transform(cam_to_global) @ ego_to_global
            p = centres @ T[:3, :3].T + T[:3, 3]
            z = p[:, 2]
            front = np.flatnonzero(z > MIN_DEPTH)
            u = np.floor(K[0, 0] * p[front, 0] / z[front] + K[0, 2]).astype(np.int64)
            v = np.floor(K[1, 1] * p[front, 1] / z[front] + K[1, 2]).astype(np.int64)
            h, w = depth.shape
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            idx, d = front[inside], depth[v[inside], u[inside]]
            seen[idx[(d > 0) & (z[idx] <= d + margin)]] = True
            rows, cols = np.nonzero(depth > 0)  # the surfaces the pixels show
            rays = np.stack([cols + 0.5, rows + 0.5, np.ones(len(rows))], axis=1) @ np.linalg.inv(K).T
            hits = rays * depth[rows, cols, None]  # z-depth: the third coordinate of the ray is 1
            cells = self.grid.world_to_index(hits @ invert_transform(T)[:3, :3].T + invert_transform(T)[:3, 3])
            cells = cells[self.grid.contains_index(cells)]
            seen[np.ravel_multi_index(cells.T, self.grid.shape)] = True
        return seen.reshape(self.grid.shape)

    def write(
        self, out: Path, scene: str, token: str, semantics: np.ndarray, mask_lidar: np.ndarray, mask_camera: np.ndarray
    ) -> Path:
        return write_labels(labels_path(Path(out) / OCC3D_DIR, scene, token), semantics, mask_lidar, mask_camera)


def sample_token(seed: int, scene: str, timestamp: int) -> str:
    """The token the nuScenes tables give the keyframe (`nuscenes_tables.make_token`)."""
    from .tables import make_token

    return make_token(seed, "sample", scene, timestamp)


def write_annotations(
    out: Path,
    scenes: Sequence[SceneRecord],
    sensors: Sequence[SensorCalibration],
    splits: Dict[str, List[str]],
    seed: int,
) -> Path:
    """``<out>/occ3d/annotations.json`` in the release's layout, from the scenes' records."""
    from .tables import make_token

    calib = {s.channel: s for s in sensors}
    infos: Dict[str, Dict[str, dict]] = {}
    for scene in scenes:
        tokens = [sample_token(seed, scene.name, s.timestamp) for s in scene.samples]
        frames: Dict[str, dict] = {}
        for k, (sample, token) in enumerate(zip(scene.samples, tokens)):
            cams = {}
            for channel, rec in sample.key_data.items():
                cal = calib[channel]
                if cal.modality != "camera":
                    continue
                cams[make_token(seed, "sample_data", scene.name, channel, rec.timestamp)] = {
                    "img_path": rec.filename,
                    "intrinsic": cal.camera_intrinsic,
                    "extrinsic": {"translation": list(cal.translation), "rotation": list(cal.rotation)},
                    "ego_pose": {"translation": list(rec.ego_translation), "rotation": list(rec.ego_rotation)},
                }
            key = next(r for r in sample.key_data.values() if calib[r.channel].modality == "lidar")
            frames[token] = {
                "timestamp": str(sample.timestamp),
                "camera_sensor": cams,
                "ego_pose": {"translation": list(key.ego_translation), "rotation": list(key.ego_rotation)},
                "gt_path": f"gts/{scene.name}/{token}/labels.npz",
                "prev": tokens[k - 1] if k > 0 else "",
                "next": tokens[k + 1] if k + 1 < len(tokens) else "",
            }
        infos[scene.name] = frames
    doc = {f"{name}_split": list(names) for name, names in splits.items()}
    doc["scene_infos"] = infos
    path = Path(out) / OCC3D_DIR / ANNOTATIONS_FILE
    write_text_atomic(path, json.dumps(doc, indent=1, sort_keys=False) + "\n")
    return path
