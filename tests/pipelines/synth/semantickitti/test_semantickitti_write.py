"""`tacocc-prep synth --layout semantickitti`: the SemanticKITTI SSC layout, read back with tacocc.semantickitti."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tacocc.grid import semantickitti_grid
from tacocc.semantickitti import (
    class_names,
    read_calib,
    read_packed,
    read_poses,
    read_raw_label,
    remap_labels,
    velodyne_to_camera2,
)

GRID = semantickitti_grid()
W, H = 320, 96
# 2 sequences x 2 labelled frames (scans 000000..000005): 00 train, 01 test; a coarse lidar keeps it fast
ARGS = [
    "--layout",
    "semantickitti",
    "--scenes",
    "2",
    "--frames",
    "2",
    "--val-scenes",
    "0",
    "--test-scenes",
    "1",
    "--image-size",
    f"{W}x{H}",
    "--azimuth-step",
    "0.7",
    "--seed",
    "5",
    "--quiet",
]
LABEL_BYTES = 256 * 256 * 32 * 2  # one uint16 per voxel
PACKED_BYTES = 256 * 256 * 32 // 8  # one bit per voxel
SSC = {name: i for i, name in enumerate(class_names())}


@pytest.fixture(scope="module")
def kitti_dir(tmp_path_factory) -> Path:
    from tacocc_prep.cli import main

    out = tmp_path_factory.mktemp("kitti") / "data"
    assert main(["synth", "--out", str(out), *ARGS]) == 0
    return out


def _seq(root: Path, seq: str = "00") -> Path:
    return root / "semantickitti" / "sequences" / seq


def _truth(root: Path, seq: str = "00") -> Path:
    return root / "semantickitti_truth" / "sequences" / seq


def _scan(root: Path, frame: int, seq: str = "00"):
    pts = np.fromfile(_seq(root, seq) / "velodyne" / f"{frame:06d}.bin", dtype="<f4").reshape(-1, 4)
    truth = np.load(_truth(root, seq) / "velodyne" / f"{frame:06d}.npy")
    return pts, truth


def _names(folder: Path) -> list:
    return sorted(p.name for p in folder.iterdir())


# --- layout -------------------------------------------------------------------------------------
def test_train_sequence_layout_and_file_sizes(kitti_dir):
    seq = _seq(kitti_dir)
    assert _names(seq) == ["calib.txt", "image_2", "poses.txt", "times.txt", "velodyne", "voxels"]
    assert _names(seq / "velodyne") == [f"{i:06d}.bin" for i in range(6)]
    assert _names(seq / "image_2") == [f"{i:06d}.png" for i in range(6)]
    assert _names(seq / "voxels") == [
        f"{i:06d}.{ext}" for i in (0, 5) for ext in ("bin", "invalid", "label", "occluded")
    ]
    for i in (0, 5):
        assert (seq / "voxels" / f"{i:06d}.label").stat().st_size == LABEL_BYTES
        for ext in ("bin", "invalid", "occluded"):
            assert (seq / "voxels" / f"{i:06d}.{ext}").stat().st_size == PACKED_BYTES
    for i in range(6):
        size = (seq / "velodyne" / f"{i:06d}.bin").stat().st_size
        assert size % 16 == 0 and size > 16 * 10_000  # float32 x, y, z, remission
        img = cv2.imread(str(seq / "image_2" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
    times = np.loadtxt(seq / "times.txt")
    assert np.allclose(times, 0.1 * np.arange(6), atol=1e-9)
    assert read_poses(seq / "poses.txt").shape == (6, 4, 4)


def test_test_sequence_has_no_labels_but_the_truth_has(kitti_dir):
    seq = _seq(kitti_dir, "01")
    assert _names(seq) == ["calib.txt", "image_2", "poses.txt", "times.txt", "velodyne", "voxels"]
    assert _names(seq / "voxels") == ["000000.bin", "000005.bin"]
    hidden = _truth(kitti_dir, "01") / "voxels"
    assert _names(hidden) == [f"{i:06d}.{ext}" for i in (0, 5) for ext in ("invalid", "label", "occluded")]
    truth = json.loads((_truth(kitti_dir, "01") / "truth.json").read_text())
    assert truth["split"] == "test" and truth["flavour"] == "small" and truth["lighting"] == "dusk"


def test_splits_json_and_config(kitti_dir):
    from tacocc_prep.synth.semantickitti.config import KittiSynthConfig

    splits = json.loads((kitti_dir / "semantickitti" / "splits.json").read_text())
    assert splits == {"train": ["00"], "val": [], "test": ["01"]}
    assert KittiSynthConfig(scenes=5, val_scenes=1, test_scenes=2).splits() == {
        "train": ["00", "01"],
        "val": ["02"],
        "test": ["03", "04"],
    }
    summary = json.loads((kitti_dir / "semantickitti_synth.json").read_text())
    assert summary["config"]["scenes"] == 2 and summary["scans_per_sequence"] == 6
    assert "workers" not in summary["config"]


# --- calibration and poses ----------------------------------------------------------------------
def test_calib_round_trip(kitti_dir):
    calib = read_calib(_seq(kitti_dir) / "calib.txt")
    assert set(calib) == {"P0", "P1", "P2", "P3", "Tr"}
    P2, Tr = calib["P2"], calib["Tr"]
    f = 718.856 * W / 1241
    assert P2[0, 0] == pytest.approx(f, rel=1e-9) and P2[1, 1] == pytest.approx(f, rel=1e-9)
    assert (P2[0, 2], P2[1, 2]) == pytest.approx((W / 2, H / 2))
    assert np.allclose(Tr[:3, :3], [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=0.02)
    assert np.allclose(Tr[:3, :3] @ Tr[:3, :3].T, np.eye(3), atol=1e-9)
    assert np.allclose(Tr[:3, 3], (-0.004, -0.076, -0.272), atol=0.002)
    K, l2c = velodyne_to_camera2(calib)
    assert np.allclose(K @ l2c[:3], P2 @ Tr, atol=1e-9)
    # camera 2 is the left colour camera: about 6 cm left of camera 0, i.e. at x = -0.06 in camera 0
    cam2_in_cam0 = -np.linalg.solve(K, P2[:, 3])
    assert cam2_in_cam0 == pytest.approx((-0.06, 0.0, 0.0), abs=0.005)
    # at KITTI's own size the numbers are KITTI's
    from tacocc_prep.synth.semantickitti.rig import projections

    P = projections(1241, 376)["P2"]
    assert P[0, 0] == pytest.approx(718.856) and P[0, 2] == pytest.approx(620.5)
    assert abs(P[0, 3] - 45.38) < 0.1 and abs(P[1, 3] + 0.1130) < 0.015 and abs(P[2, 3] - 0.00378) < 1e-5


def test_poses_follow_the_ego(kitti_dir):
    calib = read_calib(_seq(kitti_dir) / "calib.txt")
    Tr = calib["Tr"]
    poses = read_poses(_seq(kitti_dir) / "poses.txt")
    assert np.allclose(poses[0], np.eye(4), atol=1e-9)
    velo = np.linalg.inv(Tr) @ poses @ Tr  # KITTI: the velodyne pose from the camera-0 pose
    speed = json.loads((_truth(kitti_dir) / "truth.json").read_text())["ego_speed"]
    step = np.diff(velo[:, :3, 3], axis=0)
    # the ego drives forward (+x of the velodyne) at its speed, 0.1 s per scan (its lane sway adds < 1 %)
    assert np.allclose(np.linalg.norm(step, axis=1), speed * 0.1, rtol=0.01)
    assert np.all(step[:, 0] > 0.99 * np.linalg.norm(step, axis=1))
    assert np.allclose(velo[:, 2, 3], 0.0, atol=1e-6)  # flat road: no height change
    assert np.allclose(velo[:, 2, :3], [0, 0, 1], atol=1e-6)  # turns about z only


def test_poses_register_a_later_scan_onto_earlier_labels(kitti_dir):
    """Scan 5's returns on static surfaces, taken into scan 0's velodyne frame by the poses, land in scan
    0's label voxels of their class: the poses, Tr and the labels agree on where the world is."""
    calib = read_calib(_seq(kitti_dir) / "calib.txt")
    poses = read_poses(_seq(kitti_dir) / "poses.txt")
    velo = np.linalg.inv(calib["Tr"]) @ poses @ calib["Tr"]
    pts, truth = _scan(kitti_dir, 5)
    static = (truth[:, 0] == 0) & np.isin(truth[:, 1], [40, 44, 48, 50, 70, 71, 72, 80])
    p0 = pts[static, :3] @ velo[5, :3, :3].T + velo[5, :3, 3]
    inside = GRID.contains_points(p0)
    idx = GRID.world_to_index(p0[inside])
    labels = remap_labels(read_raw_label(_seq(kitti_dir) / "voxels" / "000000.label"))[tuple(idx.T)]
    want = remap_labels(truth[static, 1][inside].astype(np.uint16))
    assert inside.sum() > 5000
    assert np.mean(labels != 0) >= 0.95
    assert np.mean(labels == want) >= 0.9


# --- labels against the sensors -----------------------------------------------------------------
@pytest.mark.parametrize("frame", [0, 5])
def test_lidar_points_fall_in_label_voxels_of_their_class(kitti_dir, frame):
    pts, truth = _scan(kitti_dir, frame)
    assert len(truth) == len(pts)
    labels = remap_labels(read_raw_label(_seq(kitti_dir) / "voxels" / f"{frame:06d}.label"))
    real = (truth[:, 0] == 0) & GRID.contains_points(pts[:, :3])
    idx = GRID.world_to_index(pts[real, :3])
    lab = labels[tuple(idx.T)]
    want = remap_labels(truth[real, 1].astype(np.uint16))
    assert real.sum() > 5000
    assert np.mean(lab != 0) >= 0.95
    assert np.mean(lab == want) >= 0.9


def test_label_voxels_project_onto_pixels_of_their_class(kitti_dir):
    """Occupied voxel centres, taken into image_2 with P2 @ Tr, land on pixels of their raw id in the hidden
    per-pixel class map wherever the depth map says the voxel is the visible surface."""
    calib = read_calib(_seq(kitti_dir) / "calib.txt")
    agree = seen = 0
    for frame in (0, 5):
        raw = read_raw_label(_seq(kitti_dir) / "voxels" / f"{frame:06d}.label")
        idx = np.argwhere(raw != 0)
        c = np.c_[GRID.index_to_world(idx), np.ones(len(idx))]
        uvw = c @ (calib["P2"] @ calib["Tr"]).T  # the documented projection of a velodyne point
        K, l2c = velodyne_to_camera2(calib)
        z = (c @ l2c.T)[:, 2]
        front = z > 1.0
        u = (uvw[front, 0] / uvw[front, 2]).astype(int)
        v = (uvw[front, 1] / uvw[front, 2]).astype(int)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        cls = cv2.imread(str(_truth(kitti_dir) / "image_2" / f"{frame:06d}_class.png"), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(_truth(kitti_dir) / "image_2" / f"{frame:06d}_depth.png"), cv2.IMREAD_UNCHANGED) / 100.0
        visible = np.abs(depth[v[ok], u[ok]] - z[front][ok]) < 0.15
        lab = raw[tuple(idx[front][ok][visible].T)]
        seen += int(visible.sum())
        agree += int(np.sum(cls[v[ok][visible], u[ok][visible]] == lab))
    assert seen > 1000
    assert agree / seen >= 0.8


def test_labels_have_kitti_only_parts_and_the_mapped_classes(kitti_dir):
    """Trunks, poles and signs (parts the nuScenes classes merge away) are labelled, and the mapping sends
    each world class to the SSC class one expects by name."""
    from tacocc_prep.synth.semantickitti.world import NUSCENES_TO_RAW

    raw = read_raw_label(_seq(kitti_dir) / "voxels" / "000000.label")
    present = set(np.unique(raw).tolist())
    assert {71, 80, 81, 40, 48, 50, 70, 72} <= present
    expected = {
        "car": "car",
        "bus": "other-vehicle",
        "truck": "truck",
        "trailer": "other-vehicle",
        "construction_vehicle": "other-vehicle",
        "bicycle": "bicycle",
        "motorcycle": "motorcycle",
        "pedestrian": "person",
        "barrier": "fence",
        "driveable_surface": "road",
        "other_flat": "parking",
        "sidewalk": "sidewalk",
        "terrain": "terrain",
        "manmade": "building",
        "vegetation": "vegetation",
    }
    for world_class, ssc_name in expected.items():
        assert remap_labels(np.array([NUSCENES_TO_RAW[world_class]], np.uint16))[0] == SSC[ssc_name], world_class
    assert remap_labels(np.array([NUSCENES_TO_RAW["traffic_cone"]], np.uint16))[0] == 255  # other-object: ignored
    for raw_id, name in ((71, "trunk"), (80, "pole"), (81, "traffic-sign")):
        assert remap_labels(np.array([raw_id], np.uint16))[0] == SSC[name]


def test_invalid_and_occluded_are_plausible(kitti_dir):
    seq = _seq(kitti_dir)
    pts, truth = _scan(kitti_dir, 0)
    occupied = read_packed(seq / "voxels" / "000000.bin")
    occluded = read_packed(seq / "voxels" / "000000.occluded")
    invalid = read_packed(seq / "voxels" / "000000.invalid")
    # the input voxels are where the current scan's returns are: observed, so neither occluded nor invalid
    idx = GRID.world_to_index(pts[GRID.contains_points(pts[:, :3]), :3])
    assert occupied[tuple(idx.T)].all() and occupied.sum() == len(np.unique(idx, axis=0))
    assert not (occupied & occluded).any() and not (occupied & invalid).any()
    assert not (invalid & ~occluded).any()  # what the current scan saw, the sequence saw
    assert invalid.sum() < occluded.sum()  # the other labelled scan saw more
    assert 0.3 < occluded.mean() < 0.99
    # space the rays crossed: half-way to each return farther than 4 m
    far = (truth[:, 0] == 0) & (np.linalg.norm(pts[:, :3], axis=1) > 4.0)
    mid = pts[far, :3] / 2
    mid = mid[GRID.contains_points(mid)]
    assert len(mid) > 1000 and not occluded[tuple(GRID.world_to_index(mid).T)].any()
    # behind a building's wall, 0.6 m past the returns on it: hidden from this scan and from the sequence
    wall = (truth[:, 0] == 0) & (truth[:, 1] == 50)
    d = pts[wall, :3] / np.linalg.norm(pts[wall, :3], axis=1, keepdims=True)
    behind = pts[wall, :3] + 0.6 * d
    behind = behind[GRID.contains_points(behind)]
    assert len(behind) > 100
    vox = tuple(GRID.world_to_index(behind).T)
    assert occluded[vox].mean() >= 0.95 and invalid[vox].mean() >= 0.9


def test_noise_and_ego_returns_are_flagged(kitti_dir):
    from tacocc_prep.lidar import KITTI_EGO_BOX_MAX, KITTI_EGO_BOX_MIN

    pts, truth = _scan(kitti_dir, 0)
    assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0
    noise, ego = truth[:, 0] == 1, truth[:, 0] == 2
    assert 0 < noise.sum() < 0.05 * len(pts) and np.all(truth[noise | ego, 1] == 0)
    assert ego.sum() > 0
    assert np.all((pts[ego, :3] >= KITTI_EGO_BOX_MIN) & (pts[ego, :3] <= KITTI_EGO_BOX_MAX))
    # the velodyne sits 1.73 m above the road
    road = (truth[:, 0] == 0) & (truth[:, 1] == 40)
    assert road.sum() > 1000 and np.median(pts[road, 2]) == pytest.approx(-1.73, abs=0.02)
    # the sign panels are retroreflective: brighter than the road
    sign = (truth[:, 0] == 0) & (truth[:, 1] == 81)
    if sign.any():
        assert np.median(pts[sign, 3]) > 2 * np.median(pts[road, 3])


def test_ray_traversal_finds_exactly_the_voxels_a_dense_walk_finds():
    """The plane-crossing traversal against brute force: 20,001 points along each segment."""
    from tacocc.grid import GridSpec
    from tacocc_prep.synth.visibility import observed_voxels

    grid = GridSpec((0.0, -1.0, -0.6, 2.0, 1.0, 0.6), (0.2, 0.2, 0.2))
    rng = np.random.default_rng(1)
    origin = np.array([0.0, 0.05, 0.0])  # on the grid's x = 0 face, as the velodyne is on the SSC grid's
    ends = rng.uniform([-1, -2, -1], [3, 2, 1], (300, 3))
    dense = np.zeros(grid.shape, bool)
    t = np.linspace(0.0, 1.0, 20001)[:, None]
    for e in ends:
        idx = grid.world_to_index(origin + t * (e - origin))
        dense[tuple(idx[grid.contains_index(idx)].T)] = True
    exact = observed_voxels(origin, ends, grid)
    assert dense.sum() > 200 and np.array_equal(exact, dense)


def test_observation_grid_fast_path_matches_the_general_one():
    from tacocc_prep.synth.visibility import ObservationGrid

    rng = np.random.default_rng(0)
    og = ObservationGrid(np.array([-5.0, -30.0, -1.0]), np.array([60.0, 30.0, 6.0]))
    a = 0.07
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = (1.0, -0.5, 1.73)
    ends = T[:3, 3] + rng.uniform([-5, -25, -1.7], [50, 25, 3], (3000, 3))
    og.mark(T[:3, 3], ends)
    fast, general = og.observed(GRID, T), og.observed(GRID, T, upright_path=False)
    assert fast.any() and np.array_equal(fast, general)


# --- determinism and arguments -------------------------------------------------------------------
def _digest(root: Path) -> dict:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_bytes_whatever_the_workers(tmp_path):
    from tacocc_prep.cli import main

    args = [
        "--layout",
        "semantickitti",
        "--scenes",
        "2",
        "--frames",
        "1",
        "--val-scenes",
        "0",
        "--test-scenes",
        "1",
        "--image-size",
        "64x32",
        "--azimuth-step",
        "2",
        "--seed",
        "3",
        "--quiet",
    ]
    assert main(["synth", "--out", str(tmp_path / "a"), *args]) == 0
    assert main(["synth", "--out", str(tmp_path / "b"), *args, "--workers", "2"]) == 0
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert len(a) > 15 and a == b
    assert main(["synth", "--out", str(tmp_path / "c"), *args[:-2], "4", "--quiet"]) == 0
    assert _digest(tmp_path / "c") != a


def test_both_layouts_can_share_an_output_directory(tmp_path):
    from tacocc_prep.cli import main

    out = tmp_path / "both"
    assert (
        main(
            [
                "synth",
                "--out",
                str(out),
                "--scenes",
                "1",
                "--frames",
                "1",
                "--sweeps",
                "0",
                "--image-size",
                "32x18",
                "--quiet",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "synth",
                "--out",
                str(out),
                "--layout",
                "semantickitti",
                "--scenes",
                "1",
                "--frames",
                "1",
                "--val-scenes",
                "0",
                "--image-size",
                "32x16",
                "--azimuth-step",
                "3",
                "--quiet",
            ]
        )
        == 0
    )
    assert (out / "synth_config.json").is_file() and (out / "semantickitti_synth.json").is_file()
    assert (out / "nuscenes").is_dir() and (out / "semantickitti" / "sequences" / "00" / "calib.txt").is_file()


def test_the_nuscenes_path_builds_the_config_it_always_built(tmp_path, monkeypatch):
    """--layout is new; without it (and with every nuScenes option) the CLI hands `generate` the same
    SynthConfig as before, so the nuScenes layout's bytes cannot change."""
    import tacocc_prep.synth.nuscenes.write as gen
    from tacocc_prep.cli import main
    from tacocc_prep.synth.config import SynthConfig

    seen = []
    monkeypatch.setattr(gen, "generate", lambda cfg, out, overwrite, show_progress: seen.append(cfg))
    assert main(["synth", "--out", str(tmp_path), "--quiet"]) == 0
    assert (
        main(
            [
                "synth",
                "--out",
                str(tmp_path),
                "--layout",
                "nuscenes",
                "--sweeps",
                "3",
                "--image-size",
                "320x180",
                "--version",
                "v1.0-mini",
                "--frames",
                "2",
                "--quiet",
            ]
        )
        == 0
    )
    assert seen == [
        SynthConfig(),
        SynthConfig(sweeps=3, image_width=320, image_height=180, version="v1.0-mini", frames=2),
    ]


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["--layout", "semantickitti", "--scenes", "2", "--val-scenes", "1", "--test-scenes", "1"],
            "must leave a train scene",
        ),
        (["--layout", "semantickitti", "--sweeps", "3"], "--sweeps applies to --layout nuscenes only"),
        (["--layout", "semantickitti", "--azimuth-step", "0"], "--azimuth-step must be"),
        (["--test-scenes", "1"], "--test-scenes applies to --layout semantickitti only"),
        (["--azimuth-step", "1"], "--azimuth-step applies to --layout semantickitti only"),
        (["--layout", "kitti"], "invalid choice"),
    ],
)
def test_bad_arguments_give_a_clear_error(tmp_path, capsys, args, message):
    from tacocc_prep.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path / "x"), *args])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
