"""nuScenes-lidarseg's 32 categories -> the 16 occupancy classes (the official merge of the lidarseg challenge).

The merge is nuscenes-devkit's ``LidarsegClassMapper`` (``nuscenes/eval/lidarseg/utils.py``): the two bus
types become bus, the adult, child, police officer and construction worker become pedestrian, the flat.*
and static.manmade / static.vegetation categories their class; noise, animal, personal mobility, stroller,
wheelchair, debris, pushable_pullable, bicycle_rack, ambulance, police vehicle, static.other and the ego
vehicle become 0 (ignore). The class indices 1..16 of that challenge are this project's
(`tacocc.classes`), so the table is `tacocc.classes.NUSCENES_CATEGORY_TO_CLASS` with 0 for the rest.
In a label file, 0 means noise; so does a voxel whose nearest labelled point carries one of those.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from tacocc.classes import NUSCENES_CATEGORY_TO_CLASS

IGNORE_CLASS = 0
MAX_LIDARSEG_INDEX = 255


def category_class(name: str) -> int:
    """A nuScenes category name -> its occupancy class (0 where the merge drops it)."""
    return NUSCENES_CATEGORY_TO_CLASS.get(name, IGNORE_CLASS)


def lidarseg_lut(index_to_name: Mapping[int, str]) -> np.ndarray:
    """(256,) uint8 lookup from a lidarseg index (``category.json``'s ``index``) to the occupancy class;
    indices no category has map to 255, which the reader reports as an error."""
    lut = np.full(MAX_LIDARSEG_INDEX + 1, 255, np.uint8)
    for index, name in index_to_name.items():
        if not 0 <= int(index) < MAX_LIDARSEG_INDEX:
            raise ValueError(f"lidarseg index {index} of {name!r} is outside 0..{MAX_LIDARSEG_INDEX - 1}")
        lut[int(index)] = category_class(name)
    return lut
