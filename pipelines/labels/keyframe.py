"""One keyframe's labels from a scene's dense surfaces: voxelize in the keyframe's lidar frame, then give
every occupied voxel the class of the nearest labelled point (SurroundOcc's semantics, with scipy's
KD-tree in place of its CUDA chamfer op).

- the static surface (global frame) is taken into the keyframe's lidar frame and voxelized on the grid;
- each object annotated at the keyframe is placed at its box: its surface (box frame) goes to the
  global frame through the box, is cropped to the grown box, as SurroundOcc crops it, and voxelized;
- the labelled points are the static points of the scene's keyframes with their lidarseg class
  (`StaticSemantics`, one KD-tree per scene in the global frame) and the placed object points with
  their box's class (one small KD-tree per keyframe); a voxel centre takes the class of the nearer of
  the two nearest points, except that a voxel centre inside a (grown) box takes its box's class, as
  the points there went to the object (the ground under a car is the car's, as its bottom would be). Class 0 (noise, the categories the merge drops) becomes 255 in the dense
  labels, which the label file writes as 0.
"""

from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as np

from tacocc.geometry import invert_transform
from tacocc.grid import GridSpec
from tacocc.labelsets import IGNORE

from .boxes import Boxes, from_box_frame, inside_box
from .boxes import points_in_boxes as box_owner

_BEV_REACH = 1.0  # metres beyond the grid's corners kept by the pre-crop


class StaticSemantics:
    """The nearest labelled static point of a scene (global frame): a scipy ``cKDTree`` built once."""

    def __init__(self, points: np.ndarray, classes: np.ndarray, workers: int = 1) -> None:
        from scipy.spatial import cKDTree

        self.classes = np.asarray(classes, np.uint8)
        self.tree = cKDTree(np.asarray(points, np.float64)) if len(points) else None
        self.workers = workers

    def query(self, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(N, 3) global -> (distance (N,), class (N,)); inf / 0 where there is no labelled point."""
        if self.tree is None:
            return np.full(len(points), np.inf), np.zeros(len(points), np.uint8)
        d, i = self.tree.query(points, k=1, workers=self.workers)
        return d, self.classes[i]


class SortedCloud:
    """A large global point set sorted by x, so that a keyframe takes the slice near its sensor."""

    def __init__(self, points: np.ndarray) -> None:
        order = np.argsort(points[:, 0], kind="stable")
        self.points = np.ascontiguousarray(points[order])
        self.x = self.points[:, 0]

    def near(self, x: float, reach: float) -> np.ndarray:
        lo, hi = np.searchsorted(self.x, [x - reach, x + reach])
        return self.points[lo:hi]


def grid_reach(grid: GridSpec) -> float:
    """The largest BEV distance of a grid corner from the origin, plus a margin."""
    corners = np.abs(np.array([grid.lower[:2], grid.upper[:2]])).max(axis=0)
    return float(np.hypot(*corners)) + _BEV_REACH


def occupied(points_lidar: np.ndarray, grid: GridSpec) -> np.ndarray:
    """(N, 3) lidar-frame points -> sorted unique linear indices of the grid voxels holding them."""
    idx = grid.world_to_index(points_lidar)
    idx = idx[grid.contains_index(idx)]
    return np.unique(np.ravel_multi_index(idx.T, grid.shape)) if len(idx) else np.zeros(0, np.int64)


def place_objects(
    objects: Dict[int, np.ndarray], boxes: Boxes, scale: float, drop: float
) -> List[Tuple[int, np.ndarray]]:
    """[(box index, (M, 3) global points)] for the boxes whose instance has points, cropped to the grown box."""
    out = []
    for k, inst in enumerate(boxes.instance):
        local = objects.get(int(inst))
        if local is None or not len(local):
            continue
        local = local[inside_box(local, boxes.wlh[k], scale, drop)]
        if len(local):
            out.append((k, from_box_frame(local, boxes.center[k], boxes.rotation[k])))
    return out


def keyframe_labels(
    static_surface: SortedCloud,
    object_surfaces: Dict[int, np.ndarray],
    object_points: Dict[int, np.ndarray],
    boxes: Boxes,
    instance_class: np.ndarray,
    lidar_to_global: np.ndarray,
    semantics: StaticSemantics,
    grid: GridSpec,
    scale: float,
    drop: float,
) -> np.ndarray:
    """(X, Y, Z) uint8 labels of one keyframe: 0 free, 1..16 classes, 255 noise (see the module docstring).

    ``static_surface``: the scene's static surface points (global); ``object_surfaces`` / ``object_points``:
    per instance, the densified surface and the aggregated points, both in the box frame; ``boxes``: the
    keyframe's annotations; ``instance_class``: (I,) class per instance."""
    g2l = invert_transform(lidar_to_global)
    near = static_surface.near(float(lidar_to_global[0, 3]), grid_reach(grid))
    voxels = [occupied(near @ g2l[:3, :3].T + g2l[:3, 3], grid)]
    for _, pts in place_objects(object_surfaces, boxes, scale, drop):
        voxels.append(occupied(pts @ g2l[:3, :3].T + g2l[:3, 3], grid))
    lin = np.unique(np.concatenate(voxels))
    dense = np.zeros(grid.num_voxels, np.uint8)
    if not len(lin):
        return dense.reshape(grid.shape)
    centres = grid.index_to_world(np.stack(np.unravel_index(lin, grid.shape), axis=1))
    l2g = lidar_to_global
    dist, cls = semantics.query(centres @ l2g[:3, :3].T + l2g[:3, 3])
    placed = place_objects(object_points, boxes, scale, drop)
    if placed:
        from scipy.spatial import cKDTree

        pts = np.concatenate([p for _, p in placed]) @ g2l[:3, :3].T + g2l[:3, 3]
        obj_cls = np.concatenate([np.full(len(p), instance_class[boxes.instance[k]], np.uint8) for k, p in placed])
        d_obj, i_obj = cKDTree(pts).query(centres, k=1)
        nearer = d_obj < dist
        cls = np.where(nearer, obj_cls[i_obj], cls)
    inside = box_owner(centres @ l2g[:3, :3].T + l2g[:3, 3], boxes, scale, drop)
    boxed = inside >= 0
    cls[boxed] = instance_class[boxes.instance[inside[boxed]]]
    dense[lin] = np.where(cls == 0, IGNORE, cls)
    return dense.reshape(grid.shape)
