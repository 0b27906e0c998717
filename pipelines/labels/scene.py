"""One scene's labels, stage by stage: aggregate, clean, densify, then label and write every keyframe.

The static scene is reconstructed once per scene in the global frame and each object gathered once in
its box frame; every keyframe then takes its crop and places its objects. SurroundOcc instead
reconstructs each keyframe's whole crop again (static scene and objects together), which on the same CPU
costs 66 times as much per keyframe as all of this (benchmarks/bench_labels.py, docs/labels.md).
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np

from tacocc.errors import DataError
from tacocc.geometry import invert_transform
from tacocc.occupancy import save_occupancy

from ..lidar import read_pcd_bin
from .aggregate import SceneClouds, aggregate_scene, ego_filter, repeated_cells, thin
from .boxes import boxes_at
from .config import LabelConfig
from .ground import below_ground, ground_fill, ground_heights
from .keyframe import SortedCloud, StaticSemantics, grid_reach, keyframe_labels
from .mesh import oriented_normals, poisson_mesh, surface_points
from .scene_reader import KeyframeOutput, SceneTask
from .visibility import cameras_visible, lidar_visible, write_visibility

VISIBILITY_SWEEPS = 9  # sweeps before a keyframe whose rays its lidar mask traces (a 10-sweep input)
SEMANTIC_CELL = 0.15  # an object's labelled points, thinned: its class is one, only their places matter


@dataclass
class SceneResult:
    name: str
    written: List[str] = field(default_factory=list)  # label (and visibility) files
    skipped: List[Tuple[str, str]] = field(default_factory=list)  # (token, reason)
    seconds: Dict[str, float] = field(default_factory=lambda: defaultdict(float))
    counts: Dict[str, int] = field(default_factory=dict)


class _Stages:
    def __init__(self, seconds: Dict[str, float]) -> None:
        self.seconds = seconds

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        self.seconds[name] += time.perf_counter() - t0


def static_surface(clouds: SceneClouds, cfg: LabelConfig, threads: int = 1) -> Tuple[np.ndarray, int]:
    """The scene's static surface as points (global): the cleaned, thinned cloud, meshed unless
    ``cfg.mesh`` is off. Also returns how many points went into the mesh."""
    keep = repeated_cells(clouds.static, clouds.static_frame, cfg.noise_cell, cfg.noise_min_frames)
    pts, frame = thin(clouds.static[keep], cfg.cell, clouds.static_frame[keep])
    if not cfg.mesh or len(pts) < cfg.normal_neighbors:
        return pts, len(pts)
    normals = oriented_normals(pts, clouds.origins[frame], cfg.normal_neighbors)
    surf = tiled_surface(pts, normals, cfg)
    if cfg.mesh_reach is not None and len(surf):
        from scipy.spatial import cKDTree

        d, _ = cKDTree(pts).query(surf, k=1, distance_upper_bound=cfg.mesh_reach, workers=threads)
        surf = surf[np.isfinite(d)]
    return surf, len(pts)


def tiled_surface(points: np.ndarray, normals: np.ndarray, cfg: LabelConfig) -> np.ndarray:
    """Poisson surface points of a large oriented cloud, tile by tile: square BEV tiles of
    ``poisson_tile`` metres, each reconstructed from its points and its neighbours' within
    ``poisson_overlap`` (a Poisson surface is poor near the edge of its data) at ``poisson_depth``, so the
    octree's cell is the same whatever the scene's size; each tile keeps the surface over its own square."""
    lo = points[:, :2].min(axis=0)
    tile, pad = cfg.poisson_tile, cfg.poisson_overlap
    ij = np.floor((points[:, :2] - lo) / tile).astype(np.int64)
    out = []
    for ti, tj in sorted(set(map(tuple, ij))):
        corner = lo + np.array([ti, tj]) * tile
        near = np.all((points[:, :2] >= corner - pad) & (points[:, :2] < corner + tile + pad), axis=1)
        if near.sum() < cfg.normal_neighbors:
            continue
        v, t = poisson_mesh(points[near], normals[near], cfg.poisson_depth, cfg.min_density)
        surf = surface_points(v, t, cfg.surface_spacing)
        own = np.all((surf[:, :2] >= corner) & (surf[:, :2] < corner + tile), axis=1)
        out.append(surf[own])
    return np.concatenate(out) if out else np.zeros((0, 3))


def object_points(points: np.ndarray, cfg: LabelConfig) -> np.ndarray:
    """One instance's points in its box frame, thinned to ``object_cell``; with ``mirror_objects`` also
    their mirror image across the box's length axis (vehicles, people, cones and barriers are left-right
    symmetric, and a lidar driving past sees one side). Objects are not reconstructed: gathered over a
    whole scene in their box frame they are dense already (a Poisson surface per object, tried, added
    0.2 to 0.4 points of mIoU on two 12-keyframe synthetic scenes, for 30 to 40 s more per scene)."""
    if cfg.mirror_objects:
        points = np.concatenate([points, points * np.array([1.0, -1.0, 1.0])])
    return thin(points, cfg.object_cell)[0]


def keyframe_visibility(
    task: SceneTask, out: KeyframeOutput, occupied: np.ndarray, cfg: LabelConfig
) -> Tuple[np.ndarray, np.ndarray]:
    """(mask_lidar, mask_camera) of one keyframe (pipelines/labels/visibility.py): the rays of the keyframe
    and of the sweeps since the previous keyframe (at most 9), and the keyframe's cameras."""
    frame = task.frames[out.frame]
    l2g = frame.ego_to_global @ frame.sensor_to_ego
    g2l = invert_transform(l2g)
    first = out.frame
    while first > 0 and not task.frames[first - 1].is_key_frame and out.frame - first < VISIBILITY_SWEEPS:
        first -= 1
    rays = []
    for f in task.frames[first : out.frame + 1]:
        try:
            xyz = read_pcd_bin(f.path, f.sample_token)[:, :3].astype(np.float64)
        except DataError:
            continue  # reported while aggregating
        T = g2l @ f.ego_to_global @ f.sensor_to_ego
        xyz = xyz[ego_filter(xyz, f.sensor_to_ego, cfg)]
        rays.append((T[:3, 3], xyz @ T[:3, :3].T + T[:3, 3]))
    cams = [(c.ego_to_global @ c.sensor_to_ego, c.intrinsic, c.width, c.height) for c in out.cameras]
    return lidar_visible(rays, cfg.grid), cameras_visible(cams, l2g, occupied, cfg.grid)


def label_scene(
    task: SceneTask,
    cfg: LabelConfig,
    threads: int = 1,
    on_error: str = "stop",
    progress: Optional[Callable[[], None]] = None,
) -> SceneResult:
    """Write the labels of every keyframe of ``task`` (atomic per file); see the module docstring."""
    result = SceneResult(task.name)
    stage = _Stages(result.seconds)
    skip = (lambda token, reason: result.skipped.append((token, reason))) if on_error == "skip" else None
    ann = task.annotations
    boxless = set()
    for out in task.keyframes:  # before the heavy work, so a bad scene stops at once
        frame = task.frames[out.frame]
        if ann.count(frame.sample_index) == 0:
            if skip is None:
                raise DataError(
                    frame.path, "keyframe has no annotated boxes (its objects cannot be placed)", out.sample_token
                )
            skip(out.sample_token, f"{frame.path}: keyframe has no annotated boxes (its objects cannot be placed)")
            boxless.add(out.frame)
    with stage("read + split by boxes"):
        clouds = aggregate_scene(task.frames, ann, task.lidarseg_lut, cfg, skip)
    with stage("static surface"):
        surface, meshed = static_surface(clouds, cfg, threads)
    with stage("objects"):
        obj_surfaces = {inst: object_points(pts, cfg) for inst, pts in clouds.objects.items()}
        obj_points = {inst: thin(pts, SEMANTIC_CELL)[0] for inst, pts in obj_surfaces.items()}
    labelled, labelled_class = clouds.labelled, clouds.labelled_class
    with stage("ground"):
        sensors = np.array(
            [(task.frames[k.frame].ego_to_global @ task.frames[k.frame].sensor_to_ego)[:3, 3] for k in task.keyframes]
        )
        reach = grid_reach(cfg.grid)
        lo_xy = sensors[:, :2].min(0) - reach
        median, lowest, ground_class = ground_heights(
            labelled, labelled_class, lo_xy, sensors[:, :2].max(0) + reach, cfg.ground_cell
        )
        if cfg.mesh and cfg.below_ground is not None:
            surface = surface[~below_ground(surface, lowest, lo_xy, cfg.ground_cell, cfg.below_ground)]
        if cfg.ground_fill:
            fill, fill_class = ground_fill(median, ground_class, lo_xy, cfg.ground_cell, cfg.ground_radius)
            surface = np.concatenate([surface, fill])
            labelled, labelled_class = np.concatenate([labelled, fill]), np.concatenate([labelled_class, fill_class])
    with stage("semantics index"):
        static = SortedCloud(surface)
        semantics = StaticSemantics(labelled, labelled_class, threads)
    result.counts = {
        "static_points": int(len(clouds.static)),
        "meshed_points": int(meshed),
        "surface_points": int(len(surface)),
        "objects": len(clouds.objects),
    }
    for out in task.keyframes:
        frame = task.frames[out.frame]
        if out.frame in boxless or not clouds.keyframe_ok.get(out.frame, False):
            if progress:
                progress()
            continue  # reported above or while aggregating
        boxes = boxes_at(ann, frame.sample_index, frame.timestamp, True)
        with stage("keyframe labels"):
            labels = keyframe_labels(
                static,
                obj_surfaces,
                obj_points,
                boxes,
                ann.instance_class,
                frame.ego_to_global @ frame.sensor_to_ego,
                semantics,
                cfg.grid,
                cfg.box_scale,
                cfg.box_drop,
            )
        with stage("writing"):
            save_occupancy(out.label_path, labels)
        result.written.append(out.label_path)
        if cfg.visibility:
            with stage("visibility"):
                lidar, camera = keyframe_visibility(task, out, labels != 0, cfg)
            with stage("writing"):
                write_visibility(Path(out.visibility_path), lidar, camera)
            result.written.append(out.visibility_path)
        if progress:
            progress()
    return result
