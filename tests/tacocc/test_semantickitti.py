"""SemanticKITTI formats: bit packing, the label maps, voxel files, calibration and poses."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc import semantickitti as kitti
from tacocc.errors import DataError


def test_pack_bits_matches_hand_made_bytes():
    # 16 voxels: bits 1000 0001 | 0100 0000 -> 0x81, 0x40 (first voxel in the top bit, as the API's unpack)
    mask = np.zeros(16, bool)
    mask[[0, 7, 9]] = True
    packed = kitti.pack_bits(mask)
    assert packed.tolist() == [0x81, 0x40]
    assert kitti.unpack_bits(packed, (16,)).tolist() == mask.tolist()


def test_unpack_follows_the_api_bit_order_on_a_grid():
    # the SemanticKITTI API: uncompressed[b::8] = compressed >> (7 - b) & 1, then reshape(256, 256, 32)
    rng = np.random.default_rng(0)
    packed = rng.integers(0, 256, kitti.PACKED_BYTES, dtype=np.uint8)
    ref = np.zeros(packed.size * 8, np.uint8)
    for b in range(8):
        ref[b::8] = packed >> (7 - b) & 1
    grid = kitti.unpack_bits(packed)
    assert grid.shape == (256, 256, 32)
    assert np.array_equal(grid.reshape(-1), ref.astype(bool))
    assert np.array_equal(kitti.pack_bits(grid), packed)


def test_unpack_rejects_a_wrong_size():
    with pytest.raises(ValueError, match="expected 256"):
        kitti.unpack_bits(np.zeros(31, np.uint8), (256,))
    with pytest.raises(ValueError, match="multiple of 8"):
        kitti.pack_bits(np.zeros(12, bool))


def test_remap_by_hand():
    raw = np.array([0, 1, 10, 252, 40, 60, 52, 99, 81, 259, 13], np.uint16)
    # empty, outlier->ignore, car, moving-car->car, road, lane-marking->road, other-structure->ignore,
    # other-object->ignore, traffic-sign, moving-other-vehicle->other-vehicle, bus->other-vehicle
    assert kitti.remap_labels(raw).tolist() == [0, 255, 1, 1, 9, 9, 255, 255, 19, 5, 5]


def test_remap_rejects_unknown_raw_ids():
    with pytest.raises(DataError, match=r"\[7\]"):
        kitti.remap_labels(np.array([0, 7, 10], np.uint16), "x.label")


def test_inverse_map_round_trip():
    classes = np.arange(kitti.NUM_CLASSES)
    raw = kitti.labels_to_raw(classes)
    assert raw.dtype == np.uint16
    assert raw.tolist() == [0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81]
    assert kitti.remap_labels(raw).tolist() == classes.tolist()  # every class survives the round trip
    with pytest.raises(ValueError, match="0..19"):
        kitti.labels_to_raw(np.array([20]))


def test_class_table():
    names = kitti.class_names()
    assert len(names) == 20 and names[0] == "empty" and names[1] == "car" and names[19] == "traffic-sign"
    assert len(kitti.palette()) == 20
    assert set(kitti.learning_map().values()) == set(range(20))


def test_voxel_files_round_trip_and_bad_sizes(tmp_path):
    rng = np.random.default_rng(1)
    raw = rng.choice([0, 10, 40, 70, 1], size=kitti.GRID_SHAPE).astype(np.uint16)
    invalid = rng.random(kitti.GRID_SHAPE) < 0.1
    kitti.write_raw_label(tmp_path / "a.label", raw)
    kitti.write_packed(tmp_path / "a.invalid", invalid)
    assert (tmp_path / "a.label").stat().st_size == 256 * 256 * 32 * 2
    assert (tmp_path / "a.invalid").stat().st_size == 256 * 256 * 32 // 8
    assert np.array_equal(kitti.read_raw_label(tmp_path / "a.label"), raw)
    assert np.array_equal(kitti.read_packed(tmp_path / "a.invalid"), invalid)
    labels = kitti.load_ssc_labels(tmp_path / "a.label", tmp_path / "a.invalid")
    expected = kitti.remap_labels(raw)
    expected[invalid] = 255
    assert np.array_equal(labels, expected)
    (tmp_path / "short.label").write_bytes(b"\0" * 100)
    with pytest.raises(DataError, match="short.label: 100 bytes, expected 4194304"):
        kitti.read_raw_label(tmp_path / "short.label")
    (tmp_path / "short.invalid").write_bytes(b"\0" * 10)
    with pytest.raises(DataError, match="short.invalid: 10 bytes"):
        kitti.read_packed(tmp_path / "short.invalid")
    with pytest.raises(DataError, match="missing.label"):
        kitti.read_raw_label(tmp_path / "missing.label")


def test_calib_round_trip_and_camera_2(tmp_path):
    P2 = np.array([[718.856, 0, 607.1928, 45.38225], [0, 718.856, 185.2157, -0.1130887], [0, 0, 1, 0.003779761]])
    Tr = np.eye(4)
    Tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    Tr[:3, 3] = [-0.004, -0.076, -0.272]
    path = tmp_path / "calib.txt"
    path.write_text(kitti.format_calib({"P0": P2, "P1": P2, "P2": P2, "P3": P2}, Tr))
    calib = kitti.read_calib(path)
    assert np.allclose(calib["P2"], P2) and np.allclose(calib["Tr"], Tr)
    K, l2c = kitti.velodyne_to_camera2(calib)
    assert np.allclose(K @ l2c[:3], P2 @ Tr)
    # camera 2 sits 45.38 / 718.856 = 0.0631 m to the left of camera 0 (t_x = +0.0631 in camera coordinates)
    assert l2c[0, 3] - Tr[0, 3] == pytest.approx(45.38225 / 718.856 - 607.1928 * 0.003779761 / 718.856, abs=1e-9)
    # a point 10 m ahead of the velodyne lands near the principal point
    uvw = P2 @ Tr @ np.array([10.0, 0.0, 0.0, 1.0])
    assert uvw[0] / uvw[2] == pytest.approx(607.19 + 718.856 * (0.0631 - 0.004) / 9.73, abs=1.0)


def test_calib_errors(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("P0: 1 2 3\n")
    with pytest.raises(DataError, match="line 1"):
        kitti.read_calib(path)
    path.write_text("P0: " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(DataError, match="no P2"):
        kitti.read_calib(path)


def test_poses(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1 2.0\n")
    poses = kitti.read_poses(path)
    assert poses.shape == (2, 4, 4)
    assert poses[1, 0, 3] == 0.5 and poses[1, 2, 3] == 2.0 and poses[1, 3, 3] == 1.0
    path.write_text("1 0 0\n")
    with pytest.raises(DataError, match="expected 12"):
        kitti.read_poses(path)


def test_tokens():
    assert kitti.frame_token("08", 125) == "08_000125"
    assert kitti.split_token("08_000125") == ("08", 125)
    with pytest.raises(ValueError):
        kitti.split_token("scene-0001")
