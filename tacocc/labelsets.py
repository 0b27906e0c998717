"""`LabelSet`: what a dataset's occupancy labels mean: classes, colours, grid, target groups, paper table.

Three label sets exist: ``nuscenes`` (SurroundOcc's nuScenes-Occupancy labels, 17 classes on 200 x 200 x 16
in the lidar frame), ``occ3d`` (Occ3D-nuScenes, 18 classes on 200 x 200 x 16 at 0.4 m in the ego frame) and
``semantickitti`` (the SSC benchmark, 20 classes on 256 x 256 x 32). All use 0 for empty and 255 for
ignore (Occ3D's own files put free at 17: `tacocc.occ3d` maps between the two orders). Everything that depends on the classes (prep's tags, the model's head, the metrics, the tables
and figures) takes a `LabelSet`; the cache records the name of its label set.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple

from . import classes as nus
from . import occ3d
from . import semantickitti as kitti
from .grid import GridSpec, nuscenes_occ_grid, occ3d_grid, semantickitti_grid

EMPTY = 0
IGNORE = 255


@dataclass(frozen=True)
class LabelSet:
    name: str
    class_names: Tuple[str, ...]  # index order; 0 is empty
    palette: Tuple[Tuple[int, int, int], ...]  # RGB per class
    grid: GridSpec  # the label grid, in ``frame``
    small_targets: Tuple[str, ...]  # the k-frequency split (paper Tab. 5-6)
    large_targets: Tuple[str, ...]
    table_order: Tuple[str, ...]  # the semantic classes in the paper's column order
    published_key: str  # the table in eval/published_tables.json
    default_ranges: Tuple[float, ...]  # per-range table windows (m) when the user gives none
    description: str
    frame: str = "lidar"  # the frame of the grid: "lidar" (the keyframe's lidar sensor) or "ego" (the vehicle)

    def __post_init__(self) -> None:
        if self.class_names[0] != "empty" or len(self.palette) != len(self.class_names):
            raise ValueError(f"{self.name}: class 0 must be 'empty' and every class needs a colour")
        unknown = set(self.small_targets + self.large_targets + self.table_order) - set(self.class_names[1:])
        if unknown or sorted(self.table_order) != sorted(self.class_names[1:]):
            raise ValueError(f"{self.name}: target groups / table order name unknown classes {sorted(unknown)}")

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def semantic_classes(self) -> Tuple[str, ...]:
        return self.class_names[1:]

    def index(self, name: str) -> int:
        try:
            return self.class_names.index(name)
        except ValueError:
            raise ValueError(f"unknown {self.name} class {name!r}; known: {', '.join(self.class_names)}") from None

    @property
    def table_indices(self) -> Tuple[int, ...]:
        """Class indices in the paper's column order."""
        return tuple(self.index(c) for c in self.table_order)


NUSCENES = LabelSet(
    name="nuscenes",
    class_names=nus.CLASS_NAMES,
    palette=nus.PALETTE,
    grid=nuscenes_occ_grid(),
    small_targets=nus.SMALL_TARGETS,
    large_targets=nus.LARGE_TARGETS,
    table_order=nus.SEMANTIC_CLASSES,
    published_key="nuscenes_val",
    default_ranges=(25.0, 50.0, 100.0),
    description="nuScenes-Occupancy (SurroundOcc labels): 17 classes, 200 x 200 x 16 at 0.5 m",
)

SEMANTICKITTI = LabelSet(
    name="semantickitti",
    class_names=kitti.class_names(),
    palette=kitti.palette(),
    grid=semantickitti_grid(),
    small_targets=("person", "bicyclist", "motorcyclist", "bicycle", "motorcycle"),
    large_targets=("car", "truck", "other-vehicle"),
    # the paper's Tab. 2 (and the SSC leaderboard's) column order
    table_order=(
        "road",
        "sidewalk",
        "parking",
        "other-ground",
        "building",
        "car",
        "truck",
        "bicycle",
        "motorcycle",
        "other-vehicle",
        "vegetation",
        "trunk",
        "terrain",
        "person",
        "bicyclist",
        "motorcyclist",
        "fence",
        "pole",
        "traffic-sign",
    ),
    published_key="semantickitti_test",
    default_ranges=(),  # the SSC benchmark scores the whole 51.2 m x 51.2 m volume
    description="SemanticKITTI SSC: 20 classes, 256 x 256 x 32 at 0.2 m",
)

# Occ3D-nuScenes in tacocc's order: free first, then the 16 nuScenes classes, then "others" (the
# challenge's index 0). The table order is the challenge's: others first.
OCC3D = LabelSet(
    name="occ3d",
    class_names=("empty",) + nus.SEMANTIC_CLASSES + ("others",),
    palette=nus.PALETTE + ((0, 0, 0),),  # others is black in the Occ3D toolkits' pictures
    grid=occ3d_grid(),
    small_targets=nus.SMALL_TARGETS,
    large_targets=nus.LARGE_TARGETS,
    table_order=occ3d.CHALLENGE_CLASS_NAMES[:-1],
    published_key="occ3d_nuscenes_val",
    default_ranges=(),  # the challenge scores the whole 80 m x 80 m grid
    description="Occ3D-nuScenes: 18 classes (others, 16 nuScenes classes, free), 200 x 200 x 16 at 0.4 m, ego frame",
    frame="ego",
)

LABELSETS: Dict[str, LabelSet] = {NUSCENES.name: NUSCENES, OCC3D.name: OCC3D, SEMANTICKITTI.name: SEMANTICKITTI}


def labelset_by_name(name: str) -> LabelSet:
    try:
        return LABELSETS[name]
    except KeyError:
        raise ValueError(f"unknown label set {name!r}; known: {', '.join(LABELSETS)}") from None
