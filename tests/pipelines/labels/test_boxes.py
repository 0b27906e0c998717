"""Boxes at any lidar timestamp against nuscenes-devkit's own `get_boxes`, and which points lie in them."""

from __future__ import annotations

import numpy as np
import pytest
from pyquaternion import Quaternion

from tacocc_prep.labels.boxes import Boxes, boxes_at, grown_extent, points_in_boxes, quaternions_to_matrices, slerp
from tacocc_prep.labels.scene_reader import _annotations


def _perturbed_nuscenes(synth_dir, seed: int):
    """The synthetic world's tables with every box turned and moved at random (its agents drive
    straight, so their rotations never change between keyframes: slerp would not be exercised)."""
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-trainval", dataroot=str(synth_dir / "nuscenes"), verbose=False)
    rng = np.random.default_rng(seed)
    for ann in nusc.sample_annotation:
        q = rng.normal(size=4)
        if rng.random() < 0.3:
            q[0] = -abs(q[0])  # quaternions with w < 0 (the same rotation as -q) must interpolate the short way
        ann["rotation"] = list(q / np.linalg.norm(q))
        ann["translation"] = list(np.asarray(ann["translation"]) + rng.normal(0, 2.0, 3))
    return nusc


def _scene_samples(nusc, scene):
    out, token = [], scene["first_sample_token"]
    while token:
        out.append(nusc.get("sample", token))
        token = out[-1]["next"]
    return out


def test_boxes_at_matches_the_devkits_get_boxes_for_keyframes_and_sweeps(synth_dir):
    nusc = _perturbed_nuscenes(synth_dir, 0)
    checked = {"key": 0, "sweep": 0, "interpolated": 0}
    for scene in nusc.scene:
        samples = _scene_samples(nusc, scene)
        index = {s["token"]: k for k, s in enumerate(samples)}
        ann = _annotations(nusc, samples)
        sd = nusc.get("sample_data", samples[0]["data"]["LIDAR_TOP"])
        while sd["prev"]:  # the sweeps before the first keyframe too: the devkit returns that sample's boxes
            sd = nusc.get("sample_data", sd["prev"])
        while True:
            ours = boxes_at(ann, index[sd["sample_token"]], sd["timestamp"], sd["is_key_frame"])
            theirs = nusc.get_boxes(sd["token"])
            assert len(ours) == len(theirs) > 0
            inst = {nusc.get("sample_annotation", b.token)["instance_token"]: b for b in theirs}
            for k in range(len(ours)):
                b = inst[ann.instance_token[ours.instance[k]]]
                np.testing.assert_allclose(ours.center[k], b.center, rtol=0, atol=1e-9)
                np.testing.assert_allclose(ours.wlh[k], b.wlh, rtol=0, atol=0)
                np.testing.assert_allclose(ours.rotation[k], b.orientation.rotation_matrix, rtol=0, atol=1e-9)
            if sd["is_key_frame"]:
                checked["key"] += 1
            else:
                checked["sweep"] += 1
                sample = nusc.get("sample", sd["sample_token"])
                checked["interpolated"] += bool(sample["prev"])
            if not sd["next"]:
                break
            sd = nusc.get("sample_data", sd["next"])
    assert checked["key"] == 6 and checked["sweep"] >= 12 and checked["interpolated"] >= 6


def test_slerp_is_pyquaternions():
    rng = np.random.default_rng(1)
    q0 = rng.normal(size=(200, 4))
    q1 = rng.normal(size=(200, 4))
    q1[:50] = q0[:50] + rng.normal(0, 1e-3, (50, 4))  # nearly equal: the linear branch
    q1[50:80] = -q0[50:80] + rng.normal(0, 0.1, (30, 4))  # opposite signs: the short way round
    for amount in (0.0, 0.3, 0.5, 0.97, 1.0):
        ours = slerp(q0, q1, amount)
        for i in range(len(q0)):
            ref = Quaternion.slerp(Quaternion(q0[i]), Quaternion(q1[i]), amount)
            np.testing.assert_allclose(ours[i], ref.q, atol=1e-12)
    R = quaternions_to_matrices(q0)
    for i in range(5):
        np.testing.assert_allclose(R[i], Quaternion(q0[i]).rotation_matrix, atol=1e-12)


def _one_box(center, wlh, yaw) -> Boxes:
    q = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    return Boxes(np.array([0]), np.asarray([center], float), np.asarray([wlh], float), quaternions_to_matrices(q[None]))


def test_points_in_boxes_is_the_devkits_points_in_box_and_grows_like_surroundocc():
    from nuscenes.utils.data_classes import Box
    from nuscenes.utils.geometry_utils import points_in_box

    rng = np.random.default_rng(2)
    centers = rng.uniform(-20, 20, (6, 3))
    wlh = rng.uniform(0.5, 5.0, (6, 3))
    yaws = rng.uniform(-np.pi, np.pi, 6)
    pts = centers[rng.integers(0, 6, 20000)] + rng.uniform(-3, 3, (20000, 3))  # around the boxes, some in two
    boxes = Boxes(
        np.arange(6),
        centers,
        wlh,
        quaternions_to_matrices(np.stack([np.cos(yaws / 2), 0 * yaws, 0 * yaws, np.sin(yaws / 2)], 1)),
    )
    owner = points_in_boxes(pts, boxes)
    expected = np.full(len(pts), -1)
    for k in range(5, -1, -1):  # the first box wins where boxes overlap
        inside = points_in_box(Box(centers[k], wlh[k], Quaternion(axis=[0, 0, 1], angle=yaws[k])), pts.T)
        expected[inside] = k
    assert 2000 < (expected >= 0).sum() < 18000
    np.testing.assert_array_equal(owner, expected)

    # grown as SurroundOcc grows them: a 2 x 4 x 1.5 box (w, l, h) at the origin, yaw 0, scale 1.1, 0.1 m lower
    lo, hi = grown_extent(np.array([2.0, 4.0, 1.5]), 1.1, 0.1)
    np.testing.assert_allclose(lo, [-2.2, -1.1, -0.85])
    np.testing.assert_allclose(hi, [2.2, 1.1, -0.85 + 1.65])
    probe = np.array(
        [[2.19, 0, 0], [2.21, 0, 0], [0, 1.09, 0], [0, 0, -0.84], [0, 0, -0.86], [0, 0, 0.79], [0, 0, 0.81]]
    )
    owner = points_in_boxes(probe, _one_box([0, 0, 0], [2.0, 4.0, 1.5], 0.0), 1.1, 0.1)
    np.testing.assert_array_equal(owner, [0, -1, 0, 0, -1, 0, -1])
    # turned 90 degrees, the length runs along y
    owner = points_in_boxes(
        np.array([[0, 2.1, 0], [2.1, 0, 0]]), _one_box([0, 0, 0], [2.0, 4.0, 1.5], np.pi / 2), 1.1, 0.1
    )
    np.testing.assert_array_equal(owner, [0, -1])


@pytest.mark.parametrize("n", [0, 1])
def test_points_in_boxes_with_nothing(n):
    boxes = (
        _one_box([0, 0, 0], [1, 1, 1], 0.0)
        if n
        else Boxes(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    )
    assert points_in_boxes(np.zeros((0, 3)), boxes).shape == (0,)
    assert (points_in_boxes(np.full((3, 3), 5.0), boxes) == -1).all()
