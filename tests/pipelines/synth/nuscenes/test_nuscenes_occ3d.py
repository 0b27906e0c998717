"""The synthetic world's Occ3D-nuScenes labels (`tacocc-prep synth --occ3d`), checked against the world's
hidden truth: the devkit's tokens and poses, the lidar returns, the cameras' depth maps."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from tacocc.geometry import invert_transform, pose_matrix
from tacocc.grid import nuscenes_occ_grid, occ3d_grid
from tacocc.occ3d import FREE, OTHERS, labels_path, read_annotations, read_labels
from tacocc.occupancy import label_path, load_occupancy

G3 = occ3d_grid()


def _keyframes(nusc):
    for scene in nusc.scene:
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            yield scene["name"], sample
            token = sample["next"]


def _apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def test_layout_and_annotations_follow_the_release(synth_dir, nusc):
    root = synth_dir / "occ3d"
    ann = read_annotations(root)
    splits = json.loads((synth_dir / "nuscenes" / "v1.0-trainval" / "splits.json").read_text())
    assert ann["splits"] == splits
    doc = json.loads((root / "annotations.json").read_text())
    for scene, sample in _keyframes(nusc):
        info = doc["scene_infos"][scene][sample["token"]]
        assert info["gt_path"] == f"gts/{scene}/{sample['token']}/labels.npz" and (root / info["gt_path"]).is_file()
        assert info["prev"] == sample["prev"] and info["next"] == sample["next"]
        assert int(info["timestamp"]) == sample["timestamp"] and len(info["camera_sensor"]) == 6
        cam = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
        assert info["camera_sensor"][cam["token"]]["img_path"] == cam["filename"]
        ego = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        assert np.allclose(info["ego_pose"]["translation"], ego["translation"])
    # scene_infos lists each scene's samples in time order
    for scene in nusc.scene:
        tokens = [s["token"] for name, s in _keyframes(nusc) if name == scene["name"]]
        assert ann["scenes"][scene["name"]] == tokens


def test_semantics_are_the_worlds_labels_on_occ3ds_grid(synth_dir, nusc):
    """The same world as the SurroundOcc-style labels, voxelized on the other grid in the ego frame: an
    occupied Occ3D voxel's centre, taken to the lidar frame, lands in a SurroundOcc voxel of the same class
    most of the time (the grids differ: 0.4 against 0.5 m). Nothing is 'others'."""
    gs = nuscenes_occ_grid()
    for scene, sample in _keyframes(nusc):
        frame = read_labels(labels_path(synth_dir / "occ3d", scene, sample["token"]))
        assert frame.semantics.dtype == np.uint8 and not (frame.semantics == OTHERS).any()
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        lidar_to_ego = pose_matrix(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]))
        surround = load_occupancy(label_path(synth_dir / "occupancy", sd["filename"]), gs)
        occupied = np.argwhere(frame.semantics != FREE)
        idx = gs.world_to_index(_apply(invert_transform(lidar_to_ego), G3.index_to_world(occupied)))
        inside = gs.contains_index(idx)  # Occ3D's grid reaches 5.4 m up, SurroundOcc's 3 m above the lidar
        agree = surround[tuple(idx[inside].T)] == frame.semantics[tuple(occupied[inside].T)]
        assert 5000 < len(occupied) and inside.mean() > 0.95 and agree.mean() > 0.88
        # the ego frame: the road is the layer just below z = 0 under the ego
        assert frame.semantics[100, 100, 2] == 11 or frame.semantics[100, 100, 1] == 11


def test_lidar_mask_holds_every_real_return(synth_dir, nusc):
    """Each real return of the keyframe sweep lies in a lidar-visible voxel, which is occupied."""
    for scene, sample in _keyframes(nusc):
        frame = read_labels(labels_path(synth_dir / "occ3d", scene, sample["token"]))
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        lidar_to_ego = pose_matrix(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]))
        pts = np.fromfile(synth_dir / "nuscenes" / sd["filename"], "<f4").reshape(-1, 5)
        flags = np.load(synth_dir / "ground_truth" / "lidar" / (Path(sd["filename"]).name + ".npy"))[:, 0]
        idx = G3.world_to_index(_apply(lidar_to_ego, pts[flags == 0, :3].astype(np.float64)))
        idx = idx[G3.contains_index(idx)]
        assert len(idx) > 10000
        assert frame.mask_lidar[tuple(idx.T)].all()
        assert (frame.semantics[tuple(idx.T)] != FREE).mean() > 0.99
        # rays observe the free space they cross: far more lidar-visible voxels than returns' voxels
        assert frame.mask_lidar.sum() > 5 * len(np.unique(idx, axis=0))


def test_camera_mask_sees_the_surfaces_and_not_behind_walls(synth_dir, nusc):
    """From the cameras' hidden depth maps: the voxels of the surfaces a camera shows are camera-visible;
    the points 1 m behind a building wall the camera sees are (almost) never visible; the ego's own
    footprint on the road, hidden under the car, is not visible."""
    for scene, sample in _keyframes(nusc):
        frame = read_labels(labels_path(synth_dir / "occ3d", scene, sample["token"]))
        shown, behind = [], []
        for channel in ("CAM_FRONT", "CAM_BACK_LEFT", "CAM_BACK"):
            sd = nusc.get("sample_data", sample["data"][channel])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            K, cam_to_ego = np.asarray(cs["camera_intrinsic"]), pose_matrix(cs)
            stem = Path(sd["filename"]).stem
            truth = synth_dir / "ground_truth" / "cameras" / channel
            depth = cv2.imread(str(truth / f"{stem}_depth.png"), cv2.IMREAD_UNCHANGED) / 100.0
            cls = cv2.imread(str(truth / f"{stem}_class.png"), cv2.IMREAD_UNCHANGED)
            v, u = np.nonzero(depth > 0)
            v, u = v[::5], u[::5]
            rays = np.stack([u + 0.5, v + 0.5, np.ones(len(u))], 1) @ np.linalg.inv(K).T
            hit = rays * depth[v, u, None]
            unit = rays / np.linalg.norm(rays, axis=1, keepdims=True)
            for pts, out, keep in ((hit, shown, np.ones(len(u), bool)), (hit + unit, behind, cls[v, u] == 15)):
                idx = G3.world_to_index(_apply(cam_to_ego, pts))
                ok = G3.contains_index(idx) & keep
                out.append(frame.mask_camera[tuple(idx[ok].T)])
        shown, behind = np.concatenate(shown), np.concatenate(behind)
        # depth PNGs hold centimetres: a point rounded across a voxel face is the rare miss
        assert len(shown) > 5000 and shown.mean() > 0.97
        assert len(behind) > 300 and behind.mean() < 0.12
        assert not frame.mask_camera[99:102, 99:101, 2].any()  # the road under the ego
        assert frame.mask_camera.mean() > 0.1
