"""The nuScenes-Occupancy class table (SurroundOcc labels): indices, names, the paper's palette.

Index 0 is empty (free space), 1..16 are the semantic classes, 255 is ignore (noise in the label file);
`EMPTY` and `IGNORE` are `tacocc.labelsets`' (every label set shares them).
"""

from __future__ import annotations

from typing import Dict, Tuple

import numpy as np

NUM_CLASSES: int = 17  # empty + 16 semantic classes

CLASS_NAMES: Tuple[str, ...] = (
    "empty",
    "barrier",
    "bicycle",
    "bus",
    "car",
    "construction_vehicle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "trailer",
    "truck",
    "driveable_surface",
    "other_flat",
    "sidewalk",
    "terrain",
    "manmade",
    "vegetation",
)
SEMANTIC_CLASSES: Tuple[str, ...] = CLASS_NAMES[1:]
CLASS_INDEX: Dict[str, int] = {name: i for i, name in enumerate(CLASS_NAMES)}

# RGB, from the paper's figures. Empty is drawn white, ignore black.
PALETTE: Tuple[Tuple[int, int, int], ...] = (
    (255, 255, 255),
    (255, 120, 50),
    (255, 192, 203),
    (255, 255, 0),
    (0, 150, 245),
    (0, 255, 255),
    (200, 180, 0),
    (255, 0, 0),
    (255, 240, 150),
    (135, 60, 0),
    (160, 32, 240),
    (255, 0, 255),
    (139, 137, 137),
    (75, 0, 75),
    (150, 240, 80),
    (230, 230, 250),
    (0, 175, 0),
)
IGNORE_COLOR: Tuple[int, int, int] = (0, 0, 0)

# The evaluation's k-frequency split (paper Tab. 5-6): which classes count as small or large targets.
SMALL_TARGETS: Tuple[str, ...] = ("pedestrian", "bicycle", "motorcycle", "traffic_cone", "barrier")
LARGE_TARGETS: Tuple[str, ...] = ("car", "bus", "truck", "trailer", "construction_vehicle")
THINGS: Tuple[str, ...] = CLASS_NAMES[1:11]
STUFF: Tuple[str, ...] = CLASS_NAMES[11:]

# nuScenes annotation categories (sample_annotation -> instance -> category.name) to occupancy classes.
# This is the standard 32 -> 16 merge used for nuScenes-lidarseg and the occupancy benchmarks; static
# categories that have no box (flat.*, static.*) are listed for lidarseg use.
NUSCENES_CATEGORY_TO_CLASS: Dict[str, int] = {
    "movable_object.barrier": CLASS_INDEX["barrier"],
    "vehicle.bicycle": CLASS_INDEX["bicycle"],
    "vehicle.bus.bendy": CLASS_INDEX["bus"],
    "vehicle.bus.rigid": CLASS_INDEX["bus"],
    "vehicle.car": CLASS_INDEX["car"],
    "vehicle.construction": CLASS_INDEX["construction_vehicle"],
    "vehicle.motorcycle": CLASS_INDEX["motorcycle"],
    "human.pedestrian.adult": CLASS_INDEX["pedestrian"],
    "human.pedestrian.child": CLASS_INDEX["pedestrian"],
    "human.pedestrian.construction_worker": CLASS_INDEX["pedestrian"],
    "human.pedestrian.police_officer": CLASS_INDEX["pedestrian"],
    "movable_object.trafficcone": CLASS_INDEX["traffic_cone"],
    "vehicle.trailer": CLASS_INDEX["trailer"],
    "vehicle.truck": CLASS_INDEX["truck"],
    "flat.driveable_surface": CLASS_INDEX["driveable_surface"],
    "flat.other": CLASS_INDEX["other_flat"],
    "flat.sidewalk": CLASS_INDEX["sidewalk"],
    "flat.terrain": CLASS_INDEX["terrain"],
    "static.manmade": CLASS_INDEX["manmade"],
    "static.vegetation": CLASS_INDEX["vegetation"],
}


def class_index(name: str) -> int:
    """Index of a class by name; a clear error for an unknown name."""
    try:
        return CLASS_INDEX[name]
    except KeyError:
        raise ValueError(f"unknown class {name!r}; known: {', '.join(CLASS_NAMES)}") from None


def palette_array() -> np.ndarray:
    """(256, 3) uint8 lookup table: row i is the colour of label i; 255 (ignore) is black,
    unused rows are magenta-grey so that an invalid label is visible in a picture."""
    lut = np.full((256, 3), (128, 0, 128), dtype=np.uint8)
    lut[: len(PALETTE)] = np.asarray(PALETTE, dtype=np.uint8)
    from .labelsets import IGNORE  # labelsets imports this table

    lut[IGNORE] = IGNORE_COLOR
    return lut


def colorize(labels: np.ndarray) -> np.ndarray:
    """Labels of any shape (integers 0..16 or 255) -> RGB uint8 of shape labels.shape + (3,)."""
    labels = np.asarray(labels)
    if not np.issubdtype(labels.dtype, np.integer):
        raise TypeError(f"colorize expects integer labels, got {labels.dtype}")
    idx = labels.astype(np.int64)
    idx = np.where((idx < 0) | (idx > 255), 254, idx)  # 254 is unused: drawn as 'invalid'
    return palette_array()[idx]


def __getattr__(name: str):
    # `from tacocc.classes import IGNORE` as before; the values live in tacocc.labelsets, which imports
    # this module (so this one cannot import it at the top)
    if name in ("EMPTY", "IGNORE"):
        from . import labelsets

        return getattr(labelsets, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
