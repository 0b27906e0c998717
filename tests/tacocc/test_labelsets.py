"""Label sets: the two class tables, the paper's column orders and the target groups per dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tacocc.labelsets import NUSCENES, SEMANTICKITTI, labelset_by_name
from tacocc.targets import target_counts

PUBLISHED = Path(__file__).resolve().parents[2] / "eval" / "published_tables.json"


def test_sizes_and_grids():
    assert (NUSCENES.num_classes, NUSCENES.grid.shape) == (17, (200, 200, 16))
    assert (SEMANTICKITTI.num_classes, SEMANTICKITTI.grid.shape) == (20, (256, 256, 32))
    assert labelset_by_name("semantickitti") is SEMANTICKITTI
    with pytest.raises(ValueError, match="unknown label set"):
        labelset_by_name("waymo")


def test_table_orders_are_the_papers():
    pub = json.loads(PUBLISHED.read_text())
    assert list(SEMANTICKITTI.table_order) == pub["semantickitti_test"]["classes"]
    row = pub["nuscenes_val"]["rows"][0]["per_class"]
    assert set(NUSCENES.table_order) == set(row)
    # road is class 9, sidewalk 11, parking 10: Tab. 2 starts road, sidewalk, parking
    assert SEMANTICKITTI.table_indices[:3] == (9, 11, 10)


def test_kitti_target_counts_by_hand():
    labels = np.zeros((20, 20, 4), np.uint8)
    person, car, truck, road = (SEMANTICKITTI.index(c) for c in ("person", "car", "truck", "road"))
    labels[1, 1, 1] = person
    labels[5, 5, 1] = person  # a second, separate person
    labels[10:14, 10:12, :2] = car  # one car
    labels[0:20, 18, 0] = road  # stuff is no target
    assert target_counts(labels, "objects", SEMANTICKITTI) == (2, 1)
    assert target_counts(labels, "voxels", SEMANTICKITTI) == (2, 16)
    labels[16:19, 0:3, 0] = truck
    assert target_counts(labels, "objects", SEMANTICKITTI) == (2, 2)
    # the same values read as nuScenes classes mean something else (6 = motorcycle, 1 = barrier, 9 = trailer)
    assert target_counts(labels, "objects", NUSCENES) != (2, 2)
