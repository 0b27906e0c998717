"""Small- vs large-target assignment and the k-frequency buckets, on hand-built label volumes."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc.classes import class_index
from tacocc.targets import target_counts
from tacocc_eval.kfreq import KFrequency, assign

PED, BIKE, CONE, CAR, BUS, ROAD = (
    class_index(c) for c in ("pedestrian", "bicycle", "traffic_cone", "car", "bus", "driveable_surface")
)


def _volume() -> np.ndarray:
    return np.zeros((20, 20, 4), dtype=np.uint8)


def test_objects_are_bev_components_per_class():
    v = _volume()
    v[2, 2, 0:3] = PED  # one pedestrian, three voxels high
    v[5, 5, 0] = PED  # another one, apart
    v[6, 6, 1] = PED  # touches the previous one diagonally (8-connected in BEV): the same object
    v[5, 6, 0] = BIKE  # next to a pedestrian but another class: its own object
    v[10:16, 10:13, 0:2] = CAR  # one car, 36 voxels
    v[0:20, 18:20, 0] = ROAD  # stuff does not count
    v[0, 0, 0] = 255
    assert target_counts(v, "objects") == (3, 1)
    assert target_counts(v, "voxels") == (3 + 1 + 1 + 1, 36)
    assert assign(*target_counts(v, "objects")) == "small" and assign(*target_counts(v, "voxels")) == "large"


def test_two_cars_and_a_bus_against_two_cones():
    v = _volume()
    v[0:4, 0:2, 0] = CAR
    v[8:12, 0:2, 0] = CAR
    v[0:8, 10:13, 0:3] = BUS
    v[19, 19, 0] = CONE
    v[17, 19, 0] = CONE
    assert target_counts(v, "objects") == (2, 3)


def test_empty_volume_is_a_tie():
    assert target_counts(_volume(), "objects") == (0, 0) and assign(0, 0) == "tie"


def test_bad_rule_and_input():
    with pytest.raises(ValueError, match="rule"):
        target_counts(_volume(), "boxes")
    with pytest.raises(ValueError, match="uint8"):
        target_counts(np.zeros((2, 2, 2), np.int64))


def test_buckets_by_sample():
    kf = KFrequency("sample")
    kf.add("s0", (3, 1), np.array([1, 2]), np.array([10, 5]))  # small
    kf.add("s0", (0, 2), np.array([2, 4]), np.array([1, 7]))  # large
    kf.add("s1", (1, 1), np.array([3]), np.array([4]))  # tie
    kf.add("s1", None, None, None)  # no k: not counted
    b = kf.finish()
    assert kf.samples_with_k == 3
    assert b["small"].counts == {1: 10, 2: 5} and b["small"].groups == 1
    assert b["large"].counts == {2: 1, 4: 7} and b["tie"].counts == {3: 4}
    assert b["all"].counts == {1: 10, 2: 6, 3: 4, 4: 7} and b["all"].groups == 3 and b["all"].queries == 27


def test_buckets_by_scene_use_all_the_scenes_labels():
    kf = KFrequency("scene")
    kf.add("a", (5, 0), np.array([1]), np.array([2]))
    kf.add("a", (0, 3), np.array([4]), np.array([6]))  # scene a: 5 small vs 3 large -> small
    kf.add("b", (1, 0), np.array([1]), np.array([1]))
    kf.add("b", (0, 4), None, None)  # no k, but its labels still count: scene b is large
    kf.add("c", (9, 0), None, None)  # no k at all: in no bucket
    b = kf.finish()
    assert b["small"].counts == {1: 2, 4: 6} and b["small"].groups == 1
    assert b["large"].counts == {1: 1} and b["large"].groups == 1
    assert b["all"].groups == 2 and b["all"].queries == 9
