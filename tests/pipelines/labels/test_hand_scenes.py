"""A static plane and a moving box, labelled end to end from hand-made lidar files; every expected voxel
counted by hand (see scene_builder for the frames: the ground lies in voxel layer 6)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scene_builder import CAR, DRIVEABLE, box_surface, build_task, plane

from tacocc.classes import CLASS_INDEX
from tacocc.errors import DataError
from tacocc.grid import nuscenes_occ_grid
from tacocc.occupancy import load_occupancy
from tacocc_prep.labels.config import LabelConfig
from tacocc_prep.labels.scene import label_scene

GRID = nuscenes_occ_grid()
PLAIN = LabelConfig(mesh=False, ground_fill=False)
FAR_BOX = [((30.0, 30.0, 2.5), (1.0, 1.0, 1.0), "movable_object.trafficcone")]  # every keyframe needs a box; no points


def _plane_scene(tmp_path, n_files=3):
    pts = plane()
    seg = np.full(len(pts), DRIVEABLE)
    files = [(0.25 * i, i % 2 == 0, pts, seg if i % 2 == 0 else None) for i in range(n_files)]
    return build_task(tmp_path / "data", files, [FAR_BOX] * ((n_files + 1) // 2), tmp_path / "occ")


def _labels(task, k):
    return load_occupancy(task.keyframes[k].label_path, GRID)


def test_a_plane_is_its_40_x_40_voxels_of_layer_6(tmp_path):
    task = _plane_scene(tmp_path)
    result = label_scene(task, PLAIN)
    assert len(result.written) == 2
    for k in range(2):
        lab = _labels(task, k)
        occ = np.argwhere(lab > 0)
        assert len(occ) == 40 * 40  # x, y from -10 to 10 m: voxels 80..119
        assert set(occ[:, 2]) == {6} and occ[:, 0].min() == 80 and occ[:, 0].max() == 119 and occ[:, 1].min() == 80
        assert (lab[lab > 0] == CLASS_INDEX["driveable_surface"]).all()


def test_ground_fill_completes_the_whole_grid_at_the_planes_height(tmp_path):
    task = _plane_scene(tmp_path)
    label_scene(task, replace(PLAIN, ground_fill=True))
    lab = _labels(task, 0)
    # every column is within 60 m of the plane's edge (the farthest corner: 56.6 m): 200 x 200 voxels, all in layer 6
    assert (lab[:, :, 6] == CLASS_INDEX["driveable_surface"]).all()
    assert (np.delete(lab, 6, axis=2) == 0).all()
    label_scene(task, replace(PLAIN, ground_fill=True, ground_radius=10.0))
    cols = (_labels(task, 0)[:, :, 6] > 0).sum()
    # the plane (40 x 40) grown by 10 m: between the square 80 x 80 with its corners rounded and the full square
    assert 40 * 40 + 4 * 40 * 20 + np.pi * 20**2 * 0.9 < cols <= 80 * 80


def test_a_reconstructed_plane_stays_a_plane(tmp_path):
    task = _plane_scene(tmp_path)
    label_scene(task, replace(PLAIN, mesh=True))
    lab = _labels(task, 0)
    occ = np.argwhere(lab > 0)
    assert set(occ[:, 2]) == {6}  # nothing above or below the ground
    assert (lab[80:120, 80:120, 6] > 0).all()  # every voxel of the plane
    # the surface may reach past the points' edge by mesh_reach (0.6 m): at most one more ring of voxels
    assert occ[:, :2].min() >= 79 and occ[:, :2].max() <= 120


def _moving_box_files():
    """Keyframe 0 at t = 0 with the car at x = -4 m, a sweep at t = 0.25 s (the car at -2 m), keyframe 1 at
    t = 0.5 s (the car at 0 m), all on the plane. The car: 3.8 m long (x), 1.8 m wide, 1.24 m high on the ground. The
    ground under the car at each instant is hidden (no return there)."""
    ground = plane()
    files = []
    for t, key in ((0.0, True), (0.25, False), (0.5, True)):
        cx = -4.0 + 8.0 * t
        under = (np.abs(ground[:, 0] - cx) < 1.9) & (np.abs(ground[:, 1]) < 0.9)
        car = box_surface((cx, 0.0, -1.84 + 0.62), (3.8, 1.8, 1.24))
        pts = np.concatenate([ground[~under], car])
        seg = np.r_[np.full((~under).sum(), DRIVEABLE), np.full(len(car), CAR)]
        files.append((t, key, pts, seg if key else None))
    boxes = [
        [((-4.0, 0.0, -1.22), (1.8, 3.8, 1.24), "vehicle.car")],
        [((0.0, 0.0, -1.22), (1.8, 3.8, 1.24), "vehicle.car")],
    ]
    return files, boxes


def test_a_moving_car_is_placed_at_each_keyframe_without_a_trail(tmp_path):
    files, boxes = _moving_box_files()
    task = build_task(tmp_path / "data", files, boxes, tmp_path / "occ")
    # the noise rule needs a cell seen by two files; the ground under the car at 4..6 m is seen by keyframe 1 only
    label_scene(task, replace(PLAIN, noise_min_frames=1))
    for k, x0 in ((0, 88), (1, 96)):  # the car spans x -5.9..-2.1 m (voxels 88..95) or -1.9..1.9 m (96..103)
        lab = _labels(task, k)
        car = lab == CLASS_INDEX["car"]
        # y -0.9..0.9 m: voxels 98..101; z -1.84..-0.6 m: layers 6 (the ground under it is the car's), 7, 8 (the top)
        expected = np.zeros(GRID.shape, bool)
        expected[x0 : x0 + 8, 98:102, 6] = True
        expected[x0 : x0 + 8, 98:102, 7] = True
        expected[x0 + 1 : x0 + 7, 99:101, 7] = False  # hollow: the sides only
        expected[x0 : x0 + 8, 98:102, 8] = True
        assert car.sum() == 32 + 20 + 32
        np.testing.assert_array_equal(car, expected)
        # the rest is the ground: no trace of the car where it was or will be
        assert (lab[:, :, 7:] > 0).sum() == 20 + 32
        assert (lab[:, :, 6] == CLASS_INDEX["driveable_surface"]).sum() == 40 * 40 - 32
        assert (lab > 0).sum() == 40 * 40 + 20 + 32


def test_box_interpolation_is_what_keeps_the_sweep_out_of_the_static_scene(tmp_path):
    files, boxes = _moving_box_files()
    # the sweep claimed by keyframe 0's pose instead: its car points fall outside the box and stay as scene
    files[1] = (0.0 + 1e-6, False, files[1][2], None)  # a sweep at keyframe 0's time: boxes_at gives the car at -4 m
    task = build_task(tmp_path / "data", files, boxes, tmp_path / "occ")
    label_scene(task, replace(PLAIN, noise_min_frames=1))
    ghost = (_labels(task, 1)[:, :, 7:] > 0).sum()
    assert ghost > 20 + 32  # the sweep's car at -2 m is now static scene above the ground


def test_bad_input_names_the_file_or_is_skipped(tmp_path):
    files, boxes = _moving_box_files()
    task = build_task(tmp_path / "data", files, boxes, tmp_path / "occ")
    sweep = task.frames[1].path
    open(sweep, "wb").close()  # an empty sweep
    with pytest.raises(DataError, match="lidar file is empty") as err:
        label_scene(task, PLAIN)
    assert sweep in str(err.value)
    result = label_scene(task, replace(PLAIN, noise_min_frames=1), on_error="skip")
    assert len(result.written) == 2 and len(result.skipped) == 1 and "empty" in result.skipped[0][1]

    task = build_task(tmp_path / "data", files, boxes, tmp_path / "occ")  # the sweep written again
    seg = task.frames[2].lidarseg_path
    np.zeros(10, np.uint8).tofile(seg)  # wrong length
    with pytest.raises(DataError, match="10 labels for") as err:
        label_scene(task, PLAIN, on_error="stop")
    assert seg in str(err.value)
    result = label_scene(task, PLAIN, on_error="skip")
    assert len(result.written) == 1 and [t for t, _ in result.skipped] == ["sample1"] and seg in result.skipped[0][1]


def test_a_keyframe_without_boxes_stops_or_is_skipped(tmp_path):
    files, boxes = _moving_box_files()
    task = build_task(tmp_path / "data", files, [boxes[0], []], tmp_path / "occ")
    with pytest.raises(DataError, match="no annotated boxes") as err:
        label_scene(task, PLAIN)
    assert "sample1" in str(err.value) and task.frames[2].path in str(err.value)
    result = label_scene(task, PLAIN, on_error="skip")
    assert result.written == [task.keyframes[0].label_path] and result.skipped[0][0] == "sample1"
