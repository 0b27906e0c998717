"""The synthetic world through nuscenes-devkit: it loads, and its sensors agree with its labels."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tacocc.classes import EMPTY
from tacocc.geometry import invert_transform, pose_matrix
from tacocc.grid import nuscenes_occ_grid
from tacocc.occupancy import label_path, load_occupancy

GRID = nuscenes_occ_grid()
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def _lidar_to_global(nusc, sd_token: str) -> np.ndarray:
    sd = nusc.get("sample_data", sd_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    return pose_matrix(ep) @ pose_matrix(cs)


def _truth(synth_dir: Path, filename: str) -> np.ndarray:
    return np.load(synth_dir / "ground_truth" / "lidar" / (Path(filename).name + ".npy"))


def test_devkit_loads_every_table(nusc):
    assert len(nusc.scene) == 2
    assert len(nusc.sample) == 2 * 3
    # 7 key files per sample; 3 lidar sweeps before every keyframe
    assert len(nusc.sample_data) == 6 * 7 + 6 * 3
    assert {c["name"] for c in nusc.category} >= {"vehicle.car", "human.pedestrian.adult", "movable_object.trafficcone"}
    assert len(nusc.sample_annotation) > 0
    assert len(nusc.map) >= 1


def test_splits_json_names_train_and_val_scenes(synth_dir, nusc):
    splits = json.loads((synth_dir / "nuscenes" / "v1.0-trainval" / "splits.json").read_text())
    assert splits == {"train": ["scene-0001"], "val": ["scene-0002"]}
    assert sorted(s["name"] for s in nusc.scene) == ["scene-0001", "scene-0002"]


def test_get_sample_data_and_multisweep(nusc):
    from nuscenes.utils.data_classes import LidarPointCloud

    first = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    sample = nusc.get("sample", nusc.get("sample", first["next"])["next"])  # the scene's third keyframe
    lidar_token = sample["data"]["LIDAR_TOP"]
    path, boxes, _ = nusc.get_sample_data(lidar_token)
    assert Path(path).is_file() and len(boxes) > 0
    single = LidarPointCloud.from_file(path)
    pc, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10)
    # the keyframe + every earlier file of the scene, up to 9 (here 2 keyframes' worth: 3 + 1 + 3 + 1 + 3)
    sd, expected, lags = nusc.get("sample_data", lidar_token), 0, []
    for _ in range(10):
        p = LidarPointCloud.from_file(str(Path(nusc.dataroot) / sd["filename"])).points
        # the devkit drops returns within 1 m of the sensor in x and y (remove_close) before merging
        expected += int(np.sum(~((np.abs(p[0]) < 1.0) & (np.abs(p[1]) < 1.0))))
        lags.append(round((sample["timestamp"] - sd["timestamp"]) / 1e6, 3))
        if not sd["prev"]:
            break
        sd = nusc.get("sample_data", sd["prev"])
    assert pc.nbr_points() == expected > single.nbr_points()
    assert sorted(set(np.round(times[0], 3))) == sorted(set(lags))
    # counted by hand: 3 sweeps, keyframe 1 (0.5 s), 3 sweeps, keyframe 0 (1.0 s), then one sweep at 1.05 s
    assert len(lags) == 10 and max(lags) == pytest.approx(1.05)


def test_boxes_contain_their_lidar_points(nusc):
    """An annotation's num_lidar_pts equals the keyframe returns inside its box (the devkit's test)."""
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    sample = nusc.sample[0]
    path, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    pts = LidarPointCloud.from_file(path).points[:3]
    anns = {
        nusc.get("sample_annotation", t)["instance_token"]: nusc.get("sample_annotation", t) for t in sample["anns"]
    }
    checked = 0
    for box in boxes:
        ann = nusc.get("sample_annotation", box.token)
        if ann["num_lidar_pts"] >= 20:
            inside = points_in_box(box, pts, wlh_factor=1.05).sum()
            assert inside >= 0.95 * ann["num_lidar_pts"]
            checked += 1
    assert checked >= 3 and len(anns) == len(boxes)


def test_lidar_returns_land_in_voxels_of_their_class(synth_dir, nusc):
    """Real returns (not injected noise) fall into occupied label voxels of the class they hit."""
    from nuscenes.utils.data_classes import LidarPointCloud

    in_occupied, same_class, total = 0, 0, 0
    for sample in nusc.sample:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pts = LidarPointCloud.from_file(str(synth_dir / "nuscenes" / sd["filename"])).points.T
        truth = _truth(synth_dir, sd["filename"])
        labels = load_occupancy(label_path(synth_dir / "occupancy", sd["filename"]), GRID)
        real = (truth[:, 0] == 0) & GRID.contains_points(pts)
        idx = GRID.world_to_index(pts[real])
        lab = labels[idx[:, 0], idx[:, 1], idx[:, 2]]
        total += len(lab)
        in_occupied += int(np.sum(lab != EMPTY))
        same_class += int(np.sum(lab == truth[real, 1]))
    assert total > 10_000
    assert in_occupied / total >= 0.99
    assert same_class / total >= 0.93


def test_label_voxels_project_onto_pixels_of_their_class(synth_dir, nusc):
    """Occupied voxel centres, taken to each camera with the devkit's calibration, land on pixels of the
    same class in the per-pixel class map wherever the depth map says the voxel is the visible surface."""
    agree, seen = 0, 0
    for sample in nusc.sample[:3]:
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        labels = load_occupancy(label_path(synth_dir / "occupancy", lidar["filename"]), GRID)
        idx = np.argwhere(labels != EMPTY)
        centres = GRID.index_to_world(idx)
        l2g = _lidar_to_global(nusc, lidar["token"])
        for ch in CAMERAS:
            cam = nusc.get("sample_data", sample["data"][ch])
            cs = nusc.get("calibrated_sensor", cam["calibrated_sensor_token"])
            g2c = invert_transform(_lidar_to_global(nusc, cam["token"]))
            p = centres @ (g2c @ l2g)[:3, :3].T + (g2c @ l2g)[:3, 3]
            front = p[:, 2] > 1.0
            uv = p[front] @ np.asarray(cs["camera_intrinsic"]).T
            u, v = (uv[:, 0] / uv[:, 2]).astype(int), (uv[:, 1] / uv[:, 2]).astype(int)
            ok = (u >= 0) & (u < cam["width"]) & (v >= 0) & (v < cam["height"])
            stem = Path(cam["filename"]).stem
            cls_map = cv2.imread(
                str(synth_dir / "ground_truth" / "cameras" / ch / f"{stem}_class.png"), cv2.IMREAD_UNCHANGED
            )
            depth = (
                cv2.imread(str(synth_dir / "ground_truth" / "cameras" / ch / f"{stem}_depth.png"), cv2.IMREAD_UNCHANGED)
                / 100.0
            )
            z = p[front][ok, 2]
            visible = np.abs(depth[v[ok], u[ok]] - z) < 0.2
            lab = labels[tuple(idx[front][ok][visible].T)]
            seen += int(visible.sum())
            agree += int(np.sum(cls_map[v[ok][visible], u[ok][visible]] == lab))
    assert seen > 2000
    assert agree / seen >= 0.85


def test_every_class_and_both_flavours(synth_dir, nusc):
    """All 16 classes are labelled, and each scene's flavour matches what it holds: more small targets
    (pedestrian, bicycle, motorcycle, cone, barrier) than large ones (vehicles), or the other way round,
    counted as annotated boxes and by the evaluation's object rule on the labels."""
    from tacocc.targets import target_counts

    truths = {t["name"]: t for t in json.loads((synth_dir / "ground_truth" / "scenes.json").read_text())}
    assert {t["flavour"] for t in truths.values()} == {"large", "small"}
    present = set()
    for t in truths.values():
        for f in t["frames"]:
            present |= {int(c) for c in f["label_counts"]}
    assert present == set(range(1, 17))
    small_cats = ("human.", "vehicle.bicycle", "vehicle.motorcycle", "movable_object.")
    for scene in nusc.scene:
        flavour = truths[scene["name"]]["flavour"]
        sample = nusc.get("sample", scene["first_sample_token"])
        cats = [nusc.get("sample_annotation", a)["category_name"] for a in sample["anns"]]
        n_small = sum(c.startswith(small_cats) for c in cats)
        assert (n_small > len(cats) - n_small) == (flavour == "small")
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        small, large = target_counts(load_occupancy(label_path(synth_dir / "occupancy", lidar["filename"]), GRID))
        assert (small > large) == (flavour == "small")


def test_injected_noise_is_flagged_and_isolated(synth_dir, nusc):
    from nuscenes.utils.data_classes import LidarPointCloud

    sd = nusc.get("sample_data", nusc.sample[0]["data"]["LIDAR_TOP"])
    pts = LidarPointCloud.from_file(str(synth_dir / "nuscenes" / sd["filename"])).points.T
    truth = _truth(synth_dir, sd["filename"])
    assert len(truth) == len(pts)
    noise = truth[:, 0] == 1
    assert 0 < noise.sum() < 0.05 * len(pts)
    assert np.all(truth[noise, 1] == 255)
    ego = truth[:, 0] == 2
    assert ego.sum() > 0 and np.all(np.hypot(pts[ego, 0], pts[ego, 1]) < 4.0)


def _digest(root: Path) -> dict:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_bytes_whatever_the_workers(tmp_path):
    from tacocc_prep.cli import main

    args = [
        "--occ3d",
        "--scenes",
        "2",
        "--frames",
        "1",
        "--sweeps",
        "1",
        "--image-size",
        "64x36",
        "--seed",
        "3",
        "--quiet",
    ]
    assert main(["synth", "--out", str(tmp_path / "a"), *args]) == 0
    assert main(["synth", "--out", str(tmp_path / "b"), *args, "--workers", "2"]) == 0
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert len(a) > 20 and a == b
    assert sum(k.startswith("occ3d/gts/") for k in a) == 2 and "occ3d/annotations.json" in a
    assert main(["synth", "--out", str(tmp_path / "c"), *args[:-2], "4", "--quiet"]) == 0
    assert _digest(tmp_path / "c") != a


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scenes", "0"], "--scenes must be >= 1"),
        (["--sweeps", "12"], "--sweeps must be 0..9"),
        (["--image-size", "8x8"], "--image-size must be between"),
        (["--image-size", "big"], "expected WIDTHxHEIGHT"),
        (["--fill", "some"], "invalid choice"),
        (["--layout", "semantickitti", "--occ3d"], "--occ3d applies to --layout nuscenes only"),
    ],
)
def test_bad_arguments_give_a_clear_error(tmp_path, capsys, args, message):
    from tacocc_prep.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path / "x"), *args])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_refuses_a_foreign_non_empty_directory(tmp_path, capsys):
    from tacocc_prep.cli import main

    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path), "--scenes", "1", "--frames", "1", "--quiet"])
    assert exc.value.code == 2
    assert "not empty" in capsys.readouterr().err
    assert (tmp_path / "precious.txt").read_text() == "keep me"
