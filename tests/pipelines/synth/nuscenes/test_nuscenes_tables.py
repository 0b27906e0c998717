"""write_tables against the real nuscenes-devkit on a hand-built world: 2 scenes x 3 keyframes,
LIDAR_TOP + 6 cameras, 2 sweeps per keyframe interval, 2 agents. Every expected number below is
worked out by hand from the poses in the comments."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.splits import get_scenes_of_custom_split

from tacocc.classes import NUSCENES_CATEGORY_TO_CLASS
from tacocc.errors import DataError
from tacocc.geometry import invert_transform, make_transform, matrix_to_quaternion, transform_points, yaw_to_quaternion
from tacocc_prep.synth.nuscenes.records import (
    BoxRecord,
    MapRecord,
    SampleDataRecord,
    SampleRecord,
    SceneRecord,
    SensorCalibration,
)
from tacocc_prep.synth.nuscenes.tables import TABLES, make_token, sample_data_filename, write_tables
from tacocc_prep.synth.nuscenes.vocab import CATEGORIES

VERSION = "v1.0-synth"
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CAM_YAW = {
    "CAM_FRONT": 0,
    "CAM_FRONT_RIGHT": -55,
    "CAM_FRONT_LEFT": 55,
    "CAM_BACK": 180,
    "CAM_BACK_LEFT": 110,
    "CAM_BACK_RIGHT": -110,
}
W, H = 160, 90
KEY_DT = 500_000
LIDAR_SWEEPS = (166_000, 333_000)  # offsets within each keyframe interval
CAM_SWEEPS = (125_000, 375_000)
CAM_DELAY = 2_000  # every camera fires 2 ms after the lidar keyframe
T0 = {"scene-0001": 1_600_000_000_000_000, "scene-0002": 1_600_000_100_000_000}
STATIC_POINT = np.array([103.0, 190.0, 1.0])  # a global point behind the ego in scene-0001, in every sweep
TARGET_LIDAR = np.array([1.5, 10.0, 0.5])  # lidar frame, key file of sample 0 of scene-0001 only
MARK = 255.0  # intensity of STATIC_POINT, to find its copies after aggregation


def ego_pose(scene: str, t: int):
    """scene-0001 drives along global +y at 10 m/s from (100, 200) facing +y (yaw 90 deg);
    scene-0002 along +x from (300, 50) facing +x."""
    s = (t - T0[scene]) / 1e6
    if scene == "scene-0001":
        return (100.0, 200.0 + 10.0 * s, 0.0), tuple(yaw_to_quaternion(math.pi / 2))
    return (300.0 + 10.0 * s, 50.0, 0.0), tuple(yaw_to_quaternion(0.0))


def make_sensors():
    # LIDAR_TOP as nuScenes: x right, y forward, i.e. rotated -90 deg about the ego's z.
    sensors = [SensorCalibration("LIDAR_TOP", "lidar", (0.94, 0.0, 1.84), tuple(yaw_to_quaternion(-math.pi / 2)))]
    cam_axes = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)  # columns: camera x, y, z in the ego
    for ch in CAMERAS:
        yaw = math.radians(CAM_YAW[ch])
        rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        f = 80.9 if ch == "CAM_BACK" else 126.6
        K = [[f, 0.0, 80.0], [0.0, f, 45.0], [0.0, 0.0, 1.0]]
        t = (1.70, 0.0, 1.51) if ch == "CAM_FRONT" else (1.0 * math.cos(yaw), 1.0 * math.sin(yaw), 1.5)
        sensors.append(SensorCalibration(ch, "camera", t, tuple(matrix_to_quaternion(rz @ cam_axes)), K))
    return sensors


def lidar_times(scene):
    t0 = T0[scene]
    keys = [t0 + k * KEY_DT for k in range(3)]
    sweeps = [t0 + k * KEY_DT + o for k in range(2) for o in LIDAR_SWEEPS]
    if scene == "scene-0001":
        sweeps += [t0 - 250_000, t0 + 2 * KEY_DT + 200_000]  # one before the first, one after the last keyframe
    return keys, sorted(sweeps)


def cam_times(scene):
    t0 = T0[scene]
    keys = [t0 + k * KEY_DT + CAM_DELAY for k in range(3)]
    return keys, [t0 + k * KEY_DT + o for k in range(2) for o in CAM_SWEEPS]


def file_record(scene, channel, t, key):
    modality = "lidar" if channel == "LIDAR_TOP" else "camera"
    log = "synth-" + scene
    trans, rot = ego_pose(scene, t)
    size = (W, H) if modality == "camera" else (0, 0)
    return SampleDataRecord(channel, t, sample_data_filename(log, channel, modality, t, key), key, trans, rot, *size)


def make_scenes():
    scenes = []
    for name in T0:
        lk, ls = lidar_times(name)
        ck, cs = cam_times(name)
        samples = []
        for k in range(3):
            key_data = {"LIDAR_TOP": file_record(name, "LIDAR_TOP", lk[k], True)}
            key_data.update({ch: file_record(name, ch, ck[k], True) for ch in CAMERAS})
            ego_t, _ = ego_pose(name, lk[k])
            # The car drives 10 m ahead of the ego, facing the same way (global yaw 90 deg in scene-0001).
            yaw = math.pi / 2 if name == "scene-0001" else 0.0
            ahead = (ego_t[0], ego_t[1] + 10, 1.0) if name == "scene-0001" else (ego_t[0] + 10, ego_t[1], 1.0)
            boxes = [
                BoxRecord(
                    "car-1",
                    "vehicle.car",
                    ahead,
                    (1.9, 4.5, 1.6),
                    tuple(yaw_to_quaternion(yaw)),
                    num_lidar_pts=30,
                    attribute="vehicle.moving",
                )
            ]
            if name == "scene-0001" and k > 0:
                boxes.append(
                    BoxRecord(
                        "ped-1",
                        "human.pedestrian.adult",
                        (95.0, 205.0 + k, 0.9),
                        (0.6, 0.7, 1.8),
                        (1.0, 0.0, 0.0, 0.0),
                        num_lidar_pts=5,
                        attribute="pedestrian.moving",
                        visibility="3",
                    )
                )
            samples.append(SampleRecord(lk[k], key_data, boxes))
        sweeps = {"LIDAR_TOP": [file_record(name, "LIDAR_TOP", t, False) for t in ls]}
        sweeps.update({ch: [file_record(name, ch, t, False) for t in cs] for ch in CAMERAS})
        scenes.append(SceneRecord(name, "hand-built", "synth-town", "2020-09-13", "synth-car", samples, sweeps))
    return scenes


def lidar_points(scene, j, t, rng, sensors):
    """File j (time order) of a scene: 2 + j filler points behind the sensor, STATIC_POINT, and in the
    first keyframe of scene-0001 TARGET_LIDAR. Columns x, y, z, intensity, ring."""
    filler = np.column_stack(
        [
            rng.uniform(-10, 10, 2 + j),
            rng.uniform(-30, -5, 2 + j),
            rng.uniform(-1, 1, 2 + j),
            rng.uniform(0, 100, 2 + j),
            np.zeros(2 + j),
        ]
    )
    trans, rot = ego_pose(scene, t)
    sensor_from_global = invert_transform(
        make_transform(rot, trans) @ make_transform(sensors[0].rotation, sensors[0].translation)
    )
    static = transform_points(sensor_from_global, STATIC_POINT[None])[0]
    pts = [filler, [[*static, MARK, 0.0]]]
    if scene == "scene-0001" and t == T0[scene]:
        pts.append([[*TARGET_LIDAR, 50.0, 0.0]])
    return np.concatenate(pts).astype(np.float32)


def write_files(root: Path, scenes, sensors):
    rng = np.random.default_rng(0)
    for scene in scenes:
        lidar = sorted(
            [s.key_data["LIDAR_TOP"] for s in scene.samples] + scene.sweeps["LIDAR_TOP"], key=lambda r: r.timestamp
        )
        for j, rec in enumerate(lidar):
            path = root / rec.filename
            path.parent.mkdir(parents=True, exist_ok=True)
            lidar_points(scene.name, j, rec.timestamp, rng, sensors).tofile(path)
        for ch in CAMERAS:
            for rec in [s.key_data[ch] for s in scene.samples] + scene.sweeps[ch]:
                (root / rec.filename).parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(root / rec.filename), np.full((H, W, 3), 90, np.uint8))
    (root / "maps").mkdir(exist_ok=True)
    cv2.imwrite(str(root / "maps" / "synth-town.png"), np.full((64, 48), 255, np.uint8))


MAPS = [MapRecord("synth-town", "maps/synth-town.png")]
SPLITS = {"train": ["scene-0001"], "val": ["scene-0002"]}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    scenes, sensors = make_scenes(), make_sensors()
    write_files(root, scenes, sensors)
    counts = write_tables(root, VERSION, scenes, sensors, MAPS, SPLITS, seed=7)
    nusc = NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    return root, scenes, sensors, counts, nusc


def test_devkit_loads_with_hand_counted_tables(world):
    root, _, _, counts, nusc = world
    # 2 scenes x 3 samples; sample_data: scene-0001 lidar 3 keys + 4 sweeps + 2 outside = 9, scene-0002 7,
    # cameras 6 x (3 + 4) per scene; annotations: car 3 + pedestrian 2 in scene-0001, car 3 in scene-0002.
    expected = {
        "scene": 2,
        "sample": 6,
        "sample_data": 9 + 7 + 2 * 6 * 7,
        "ego_pose": 100,
        "sensor": 7,
        "calibrated_sensor": 7,
        "log": 2,
        "map": 1,
        "instance": 3,
        "sample_annotation": 8,
        "category": 32,
        "attribute": 8,
        "visibility": 4,
    }
    assert counts == expected
    assert {t: len(getattr(nusc, t)) for t in TABLES} == expected
    assert sorted(p.stem for p in (root / VERSION).glob("*.json")) == sorted(TABLES + ("splits",))
    for sample in nusc.sample:
        assert sorted(sample["data"]) == sorted(("LIDAR_TOP",) + CAMERAS)
    assert sum(len(s["anns"]) for s in nusc.sample) == 8
    car = [i for i in nusc.instance if nusc.get("category", i["category_token"])["name"] == "vehicle.car"]
    assert [i["nbr_annotations"] for i in car] == [3, 3]
    ped = nusc.get(
        "sample_annotation",
        [a for a in nusc.sample_annotation if a["category_name"] == "human.pedestrian.adult"][0]["token"],
    )
    assert (
        ped["visibility_token"] == "3"
        and nusc.get("attribute", ped["attribute_tokens"][0])["name"] == "pedestrian.moving"
    )
    assert nusc.get("map", nusc.log[0]["map_token"])["mask"].mask().shape == (64, 48)  # the PNG loads
    names = {c["name"]: c["index"] for c in nusc.category}
    assert set(NUSCENES_CATEGORY_TO_CLASS) <= set(names) and names["noise"] == 0 and names["vehicle.ego"] == 31
    assert nusc.get("sample_data", nusc.sample[0]["data"]["LIDAR_TOP"])["filename"].startswith(
        "samples/LIDAR_TOP/synth-scene-0001__LIDAR_TOP__"
    )


def _scene_samples(nusc, name):
    scene = [s for s in nusc.scene if s["name"] == name][0]
    tokens = [scene["first_sample_token"]]
    while nusc.get("sample", tokens[-1])["next"]:
        tokens.append(nusc.get("sample", tokens[-1])["next"])
    assert tokens[-1] == scene["last_sample_token"] and len(tokens) == scene["nbr_samples"] == 3
    return [nusc.get("sample", t) for t in tokens]


def test_boxes_land_in_the_lidar_frame(world):
    nusc = world[4]
    samples = _scene_samples(nusc, "scene-0001")
    # Ego at (100, 200 + 5k) facing +y; car 10 m ahead -> ego frame (10, 0, 1); minus the lidar mount
    # (0.94, 0, 1.84) -> (9.06, 0, -0.84); the lidar is turned -90 deg, so x = -0 and y = 9.06.
    # The car's yaw is 90 deg global, 0 in the ego, +90 deg in the lidar frame.
    for sample in samples:
        path, boxes, K = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        assert K is None and Path(path).is_file()
        car = [b for b in boxes if b.name == "vehicle.car"][0]
        np.testing.assert_allclose(car.center, [0.0, 9.06, -0.84], atol=1e-9)
        np.testing.assert_allclose(car.wlh, [1.9, 4.5, 1.6])
        assert car.orientation.yaw_pitch_roll[0] == pytest.approx(math.pi / 2)
    # The sweep before the first keyframe (t0 - 0.25 s) belongs to sample 0 and gets its boxes as they are:
    # the ego is 2.5 m further back, so the car is 12.5 m ahead -> lidar y = 12.5 - 0.94.
    first = nusc.get("sample_data", samples[0]["data"]["LIDAR_TOP"])
    pre = nusc.get("sample_data", first["prev"])
    assert pre["timestamp"] == T0["scene-0001"] - 250_000 and pre["sample_token"] == samples[0]["token"]
    car = [b for b in nusc.get_sample_data(pre["token"])[1] if b.name == "vehicle.car"][0]
    np.testing.assert_allclose(car.center, [0.0, 11.56, -0.84], atol=1e-9)
    # A sweep between keyframes belongs to the next keyframe's sample; the devkit interpolates the car,
    # which keeps pace with the ego, so it stays at (0, 9.06, -0.84).
    sweep = nusc.get("sample_data", first["next"])
    assert not sweep["is_key_frame"] and sweep["sample_token"] == samples[1]["token"]
    car = [b for b in nusc.get_sample_data(sweep["token"])[1] if b.name == "vehicle.car"][0]
    np.testing.assert_allclose(car.center, [0.0, 9.06, -0.84], atol=1e-6)
    # The sweep after the last keyframe belongs to the last sample.
    post = nusc.get("sample_data", nusc.get("sample_data", samples[2]["data"]["LIDAR_TOP"])["next"])
    assert post["next"] == "" and post["sample_token"] == samples[2]["token"]


def test_multisweep_finds_the_previous_sweeps(world):
    nusc = world[4]
    sample = _scene_samples(nusc, "scene-0001")[2]
    ref_t = T0["scene-0001"] + 2 * KEY_DT
    # Lidar files of scene-0001 in time order (offsets from t0, ms): -250, 0, 166, 333, 500, 666, 833, 1000,
    # 1200; file j holds 3 + j points (+1 in the key file at 0). From the keyframe at 1000 back to the
    # start: files j = 7..0.
    offsets = [-250_000, 0, 166_000, 333_000, 500_000, 666_000, 833_000, 1_000_000]
    counts = [3 + j + (j == 1) for j in range(8)]
    pc, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10)
    assert pc.points.shape == (4, sum(counts)) == (4, 53)
    lags = [(ref_t - (T0["scene-0001"] + o)) / 1e6 for o in offsets]
    # The devkit subtracts seconds since 1970 (~1.6e9) in float64, good to ~0.3 us.
    np.testing.assert_allclose(times[0], np.repeat(lags[::-1], counts[::-1]), rtol=0, atol=1e-6)
    # STATIC_POINT, seen from the reference keyframe: ego at (100, 210) facing +y -> ego frame (-20, -3, 1);
    # minus the mount -> (-20.94, -3, -0.84); turned into the lidar frame -> (3, -20.94, -0.84).
    static = pc.points[:3, pc.points[3] == MARK]
    assert static.shape == (3, 8)
    np.testing.assert_allclose(static, np.tile([[3.0], [-20.94], [-0.84]], 8), atol=1e-4)
    pc3, times3 = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=3)
    assert pc3.points.shape[1] == 10 + 9 + 8
    np.testing.assert_allclose(np.unique(times3), sorted(lags[-3:]), rtol=0, atol=1e-6)


def test_every_channel_is_one_chain_in_time_order(world):
    nusc, scenes = world[4], world[1]
    for scene in scenes:
        first_sample = _scene_samples(nusc, scene.name)[0]
        for channel in ("LIDAR_TOP",) + CAMERAS:
            keys, sweeps = lidar_times(scene.name) if channel == "LIDAR_TOP" else cam_times(scene.name)
            sd = nusc.get("sample_data", first_sample["data"][channel])
            while sd["prev"]:
                sd = nusc.get("sample_data", sd["prev"])
            seen = [sd]
            while sd["next"]:
                sd = nusc.get("sample_data", sd["next"])
                seen.append(sd)
            assert [s["timestamp"] for s in seen] == sorted(keys + sweeps)
            assert [s["timestamp"] for s in seen if s["is_key_frame"]] == keys
            assert len({s["token"] for s in seen}) == len(seen)
            assert all(s["channel"] == channel and Path(nusc.get_sample_data_path(s["token"])).is_file() for s in seen)


def test_point_projects_to_the_hand_computed_pixel(world):
    nusc = world[4]
    sample = _scene_samples(nusc, "scene-0001")[0]
    points, depth, im = nusc.explorer.map_pointcloud_to_image(sample["data"]["LIDAR_TOP"], sample["data"]["CAM_FRONT"])
    assert im.size == (W, H)
    # TARGET (1.5, 10, 0.5) in the lidar -> ego (10 + 0.94, -1.5, 0.5 + 1.84). The camera fires 2 ms later,
    # when the ego is 0.02 m further on; CAM_FRONT sits at (1.70, 0, 1.51) looking along ego x, so in the
    # camera x = 1.5, y = -(2.34 - 1.51) = -0.83, z = 10.94 - 0.02 - 1.70 = 9.22. Everything else lies behind.
    assert points.shape[1] == 1
    np.testing.assert_allclose(points[:2, 0], [80 + 126.6 * 1.5 / 9.22, 45 - 126.6 * 0.83 / 9.22], atol=1e-6)
    np.testing.assert_allclose(depth, [9.22], atol=1e-6)


def test_splits_round_trip(world):
    root, nusc = world[0], world[4]
    assert json.loads((root / VERSION / "splits.json").read_text()) == SPLITS
    assert get_scenes_of_custom_split("val", nusc) == ["scene-0002"]


def test_same_inputs_give_identical_bytes(world, tmp_path):
    root, scenes, sensors = world[0], world[1], world[2]
    # The same map listed once per scene is one map.
    write_tables(tmp_path, VERSION, make_scenes(), make_sensors(), MAPS * 2, SPLITS, seed=7, check_files=False)
    for name in TABLES + ("splits",):
        assert (tmp_path / VERSION / f"{name}.json").read_bytes() == (root / VERSION / f"{name}.json").read_bytes()
    assert cv2.imread(str(tmp_path / "maps" / "synth-town.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint8
    write_tables(tmp_path, "other", scenes, sensors, MAPS, SPLITS, seed=8, check_files=False)
    assert (tmp_path / "other" / "scene.json").read_bytes() != (root / VERSION / "scene.json").read_bytes()
    assert (tmp_path / "other" / "category.json").read_bytes() == (root / VERSION / "category.json").read_bytes()


def test_make_token():
    assert make_token(7, "scene", "a") == make_token(np.int64(7), "scene", "a")
    assert len(make_token("x")) == 32 and int(make_token("x"), 16) >= 0
    assert make_token(1) != make_token("1") and make_token("a", "b") != make_token("ab")
    with pytest.raises(TypeError):
        make_token(object())
    assert [c[0] for c in CATEGORIES] == list(range(32))


def _set_time(rec, t):
    rec.timestamp = t
    rec.filename = rec.filename.rsplit("__", 1)[0] + f"__{t}." + rec.filename.split(".", 1)[1]


def _drop_samples(s, _):
    s[0].samples = []


def _drop_key(s, _):
    del s[0].samples[1].key_data["CAM_BACK"]


def _unknown_category(s, _):
    s[0].samples[0].boxes[0].category = "vehicle.spaceship"


def _flat_box(s, _):
    s[1].samples[0].boxes[0].category = "flat.sidewalk"


def _sample_order(s, _):
    s[0].samples[2].timestamp = s[0].samples[0].timestamp


def _duplicate_sweep(s, _):
    _set_time(s[0].sweeps["LIDAR_TOP"][1], s[0].sweeps["LIDAR_TOP"][2].timestamp)


def _camera_key_order(s, _):
    _set_time(s[0].samples[1].key_data["CAM_FRONT"], s[0].samples[2].key_data["CAM_FRONT"].timestamp + 1)


def _sweep_in_samples(s, _):
    rec = s[0].sweeps["LIDAR_TOP"][0]
    rec.filename = rec.filename.replace("sweeps/", "samples/")


def _wrong_attribute(s, _):
    s[0].samples[0].boxes[0].attribute = "pedestrian.moving"


def _bad_quaternion(s, _):
    s[0].samples[0].key_data["LIDAR_TOP"].ego_rotation = (1.0, 1.0, 0.0, 0.0)


def _no_map(s, maps):
    s[1].location = "elsewhere"


def _two_logs(s, _):
    rec = s[0].sweeps["CAM_FRONT"][0]
    rec.filename = rec.filename.replace("synth-scene-0001", "other-log")


def _conflicting_maps(_, maps):
    maps.append(MapRecord("synth-town", "maps/other.png"))


def _category_changes(s, _):
    s[0].samples[2].boxes[0].category = "vehicle.truck"


@pytest.mark.parametrize(
    "mutate, message",
    [
        (_drop_samples, r"scenes\[0\] \(scene-0001\): scene has no samples"),
        (_drop_key, r"sample 1 \(timestamp \d+\) has no key file for channel CAM_BACK"),
        (_unknown_category, r"box 0 \(car-1\): category 'vehicle.spaceship' is not a nuScenes category"),
        (_flat_box, r"category 'flat.sidewalk' has no boxes in nuScenes"),
        (_sample_order, r"sample timestamps not increasing: sample 2"),
        (_duplicate_sweep, r"two LIDAR_TOP files at timestamp"),
        (_camera_key_order, r"CAM_FRONT key file timestamps are not in sample order"),
        (_sweep_in_samples, r"LIDAR_TOP sweep: filename 'samples/LIDAR_TOP/.*' is not like 'sweeps/LIDAR_TOP/"),
        (_wrong_attribute, r"attribute 'pedestrian.moving' does not apply to vehicle.car; use one of vehicle.moving"),
        (_bad_quaternion, r"ego_rotation must be a unit quaternion"),
        (_no_map, r"no map for location 'elsewhere'"),
        (_two_logs, r"files name more than one log: other-log, synth-scene-0001"),
        (_conflicting_maps, r"maps\[1\] \(synth-town\): two different maps for one location"),
        (_category_changes, r"category 'vehicle.truck' differs from the instance's 'vehicle.car'"),
    ],
)
def test_bad_records_fail_clearly(tmp_path, mutate, message):
    scenes, maps = make_scenes(), copy.deepcopy(MAPS)
    mutate(scenes, maps)
    with pytest.raises(DataError, match=message) as err:
        write_tables(tmp_path, VERSION, scenes, make_sensors(), maps, SPLITS, check_files=False)
    assert "\n" not in str(err.value)
    assert not (tmp_path / VERSION).exists()


def test_bad_splits_and_files_fail_clearly(world, tmp_path):
    with pytest.raises(DataError, match=r"splits: split 'val' names unknown scene 'scene-9999'"):
        write_tables(tmp_path, VERSION, make_scenes(), make_sensors(), MAPS, {"val": ["scene-9999"]}, check_files=False)
    with pytest.raises(DataError, match=r"LIDAR_TOP__\d+\.pcd\.bin: sensor file does not exist"):
        write_tables(tmp_path, VERSION, make_scenes(), make_sensors(), MAPS, SPLITS)
    # A 4-column lidar file (x, y, z, intensity) of 3 points is 48 bytes: not a multiple of 5 x 4.
    scenes = make_scenes()
    write_files(tmp_path, scenes, make_sensors())
    bad = tmp_path / scenes[1].samples[0].key_data["LIDAR_TOP"].filename
    np.zeros((3, 4), np.float32).tofile(bad)
    with pytest.raises(DataError, match=r"48 bytes is not N x 5 float32"):
        write_tables(tmp_path, VERSION, scenes, make_sensors(), MAPS, SPLITS)
    assert not (tmp_path / VERSION).exists()
