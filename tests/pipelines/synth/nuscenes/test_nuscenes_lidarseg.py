"""The synthetic world's nuScenes-lidarseg: loadable by nuscenes-devkit, one label per point, and the
classes the world's rays hit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tacocc_prep.synth.nuscenes.lidarseg import point_labels
from tacocc_prep.synth.nuscenes.vocab import CATEGORY_INDEX


def test_the_devkit_loads_lidarseg_for_every_keyframe(nusc, synth_dir, keyframe_tokens):
    from nuscenes.eval.lidarseg.utils import LidarsegClassMapper

    assert len(nusc.lidarseg) == len(keyframe_tokens) == 6
    mapper = LidarsegClassMapper(nusc)  # asserts every category has its index
    lut = np.array([mapper.fine_idx_2_coarse_idx_mapping[i] for i in range(32)], np.uint8)
    for token in keyframe_tokens:
        sd = nusc.get("sample_data", nusc.get("sample", token)["data"]["LIDAR_TOP"])
        rec = nusc.get("lidarseg", sd["token"])
        labels = np.fromfile(synth_dir / "nuscenes" / rec["filename"], np.uint8)
        points = np.fromfile(synth_dir / "nuscenes" / sd["filename"], np.float32).reshape(-1, 5)
        assert len(labels) == len(points)
        truth = np.load(synth_dir / "ground_truth" / "lidar" / (sd["filename"].split("/")[-1] + ".npy"))
        flag, cls = truth[:, 0], truth[:, 1]  # the third column says which lidar effect injected a return
        # noise and the ego's returns are the two categories for them; every real return maps back to its class
        assert (labels[flag == 1] == CATEGORY_INDEX["noise"]).all() and (
            labels[flag == 2] == CATEGORY_INDEX["vehicle.ego"]
        ).all()
        real = flag == 0
        np.testing.assert_array_equal(lut[labels[real]], cls[real])
        assert len(np.unique(labels)) >= 8
    table = json.loads((synth_dir / "nuscenes" / "v1.0-trainval" / "lidarseg.json").read_text())
    assert all(r["token"] == r["sample_data_token"] for r in table)


def test_point_labels_by_hand():
    flags = np.array([0, 0, 0, 1, 2, 0])
    cls = np.array([11, 15, 4, 255, 255, 16], np.uint8)
    inst = np.array([-1, -1, 7, -1, -1, -1])
    out = point_labels(flags, cls, inst, {7: "vehicle.car", 8: "human.pedestrian.adult"})
    assert out.tolist() == [24, 28, 17, 0, 31, 30]
    with pytest.raises(ValueError, match="no lidarseg category"):
        point_labels(np.array([0]), np.array([4], np.uint8), np.array([-1]), {})  # a car class without its instance
