"""The 32-to-16 merge against nuscenes-devkit's own `LidarsegClassMapper`, and by hand."""

from __future__ import annotations

from tacocc.classes import CLASS_INDEX
from tacocc_prep.labels.classmap import category_class, lidarseg_lut
from tacocc_prep.synth.nuscenes.vocab import CATEGORIES


def test_lidarseg_lut_is_the_devkits_challenge_mapping(nusc):
    from nuscenes.eval.lidarseg.utils import LidarsegClassMapper

    devkit = LidarsegClassMapper(nusc).get_fine_idx_2_coarse_idx()
    lut = lidarseg_lut(nusc.lidarseg_idx2name_mapping)
    assert len(devkit) == 32
    for fine, coarse in devkit.items():
        assert lut[fine] == coarse, nusc.lidarseg_idx2name_mapping[fine]
    assert (lut[32:] == 255).all()  # no category: an error for the reader


def test_the_merge_by_hand():
    index = {name: i for i, name, _ in CATEGORIES}
    lut = lidarseg_lut({i: name for i, name, _ in CATEGORIES})
    by_hand = {
        "vehicle.bus.bendy": "bus",
        "vehicle.bus.rigid": "bus",
        "human.pedestrian.child": "pedestrian",
        "human.pedestrian.police_officer": "pedestrian",
        "human.pedestrian.construction_worker": "pedestrian",
        "movable_object.trafficcone": "traffic_cone",
        "flat.other": "other_flat",
        "static.manmade": "manmade",
        "vehicle.construction": "construction_vehicle",
    }
    for name, cls in by_hand.items():
        assert lut[index[name]] == CLASS_INDEX[cls] == category_class(name)
    dropped = [
        "noise",
        "animal",
        "human.pedestrian.stroller",
        "human.pedestrian.wheelchair",
        "human.pedestrian.personal_mobility",
        "movable_object.debris",
        "movable_object.pushable_pullable",
        "static_object.bicycle_rack",
        "vehicle.emergency.ambulance",
        "vehicle.emergency.police",
        "static.other",
        "vehicle.ego",
    ]
    assert all(lut[index[n]] == 0 == category_class(n) for n in dropped)
    assert sorted(set(lut[:32].tolist())) == list(range(17))  # every class 1..16 is reached
