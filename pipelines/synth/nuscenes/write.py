"""Generate a synthetic dataset in the nuScenes layout, with SurroundOcc-style labels and hidden truth.

Output, under ``out``:

    nuscenes/                  the dataroot, exactly as nuScenes lays it out
      <version>/*.json         the 13 tables + splits.json (train / val scene names)
      samples/<CHANNEL>/...    keyframes: LIDAR_TOP .pcd.bin (5 float32 columns), CAM_* .jpg
      sweeps/LIDAR_TOP/...     the lidar sweeps between keyframes (20 Hz)
      lidarseg/<version>/<token>_lidarseg.bin   nuScenes-lidarseg of the keyframes (uint8 per point, 32 classes;
                               <version>/lidarseg.json lists them; pipelines/synth/nuscenes/lidarseg.py)
      maps/<location>.png      a semantic prior mask per map location
    occupancy/samples/<lidar file name>.npy   labels: (N, 4) uint8 rows x, y, z, class (lidar frame)
    occ3d/                     with --occ3d: Occ3D-nuScenes labels (gts/<scene>/<token>/labels.npz, annotations.json;
                               pipelines/synth/nuscenes/occ3d.py)
    ground_truth/              what no real dataset has, for checking prep:
      cameras/<CHANNEL>/<image stem>_class.png  per-pixel class (255 = sky)
      cameras/<CHANNEL>/<image stem>_depth.png  uint16 z-depth in centimetres (0 = sky)
      lidar/<pcd file name>.npy                 (N, 3) uint8 per point: flag (0 real, 1 injected noise,
                                                2 ego body), the class of the surface hit (255: none) and
                                                the effect that injected it (1 clutter, 2 mirror ghost;
                                                pipelines/synth/lidar_effects.py)
      scenes.json                               per scene: lighting, weather, flavour, noise rate, ...
    synth_config.json          the config; written last, so its presence means the run finished

Each scene is generated from its own random stream (seed, scene index), so the bytes do not depend on
the number of workers.
"""

from __future__ import annotations

import json
import os
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from tacocc.geometry import matrix_to_quaternion, yaw_to_quaternion
from tacocc.grid import nuscenes_occ_grid
from tacocc.io import write_bytes_atomic, write_text_atomic
from tacocc.occupancy import save_occupancy

from ..config import SynthConfig
from ..files import imwrite_atomic, npy_atomic
from ..lidar_effects import GHOST_RATE
from ..meshes import merge
from ..scene_pool import LAYOUT_OUTPUTS, StageTimer, prepare_output, run_scenes
from ..world import KEYFRAME_INTERVAL, SWEEP_INTERVAL, World, build_world
from .records import BoxRecord, MapRecord, SampleDataRecord, SampleRecord, SceneRecord
from .rig import CAMERA_CHANNELS, LIDAR_CHANNEL, calibrations, lidar_ray_directions, lidar_to_ego, make_cameras

BASE_TIMESTAMP = 1_600_000_000_000_000  # microseconds
ANNOTATION_RANGE = 60.0  # boxes are annotated when within this BEV distance of the ego
CONFIG_FILE = LAYOUT_OUTPUTS["nuscenes"][1]


@dataclass
class ScenePaths:
    dataroot: Path
    occ_root: Path
    truth: Path


def paths_for(out: Path) -> ScenePaths:
    return ScenePaths(out / "nuscenes", out / "occupancy", out / "ground_truth")


def scene_name(i: int) -> str:
    return f"scene-{i + 1:04d}"


def log_name(cfg: SynthConfig, i: int) -> str:
    return f"s{cfg.seed:03d}-2026-01-{(i % 28) + 1:02d}-10-00-00+0000"


MAP_RESOLUTION = 0.1  # metres per pixel, as the devkit's MapMask assumes
MAP_MARGIN = 50.0  # metres between the world's edge and the map's origin


def global_offset(world: World) -> np.ndarray:
    """Where the world's origin sits in the written global frame. The devkit's map mask puts global
    (0, 0) at its bottom-left pixel, so the whole world must have positive coordinates, as in nuScenes."""
    from ..world import WORLD_HALF_WIDTH

    return np.array([MAP_MARGIN - world.x_range[0], MAP_MARGIN + WORLD_HALF_WIDTH, 0.0])


def _map_mask(world: World, path: Path) -> None:
    """The drivable area (255) on 0 at 0.1 m per pixel, global (0, 0) at the bottom-left pixel."""
    from ..world import WORLD_HALF_WIDTH

    x0, x1 = world.x_range
    off = global_offset(world)
    width = int(np.ceil((x1 - x0 + 2 * MAP_MARGIN) / MAP_RESOLUTION))
    height = int(np.ceil((2 * WORLD_HALF_WIDTH + 2 * MAP_MARGIN) / MAP_RESOLUTION))
    y_global = (height - 1 - np.arange(height) + 0.5) * MAP_RESOLUTION  # row 0 is the top
    x_global = (np.arange(width) + 0.5) * MAP_RESOLUTION
    road_rows = np.abs(y_global - off[1]) <= world.road_half
    road_cols = (x_global - off[0] >= x0) & (x_global - off[0] <= x1)
    img = (road_rows[:, None] & road_cols[None, :]).astype(np.uint8) * 255
    imwrite_atomic(path, img)


def generate_scene(
    cfg: SynthConfig, index: int, out: Path, threads: int = 0, progress: Optional[Callable[[], None]] = None
) -> Tuple[SceneRecord, dict, Dict[str, float]]:
    """Generate one scene's files; returns its records, its hidden-truth summary and seconds per stage."""
    from ..render import RayCaster, pixel_rays, render_camera
    from .labels import LabelVoxelizer
    from .lidar import cast_lidar
    from .lidarseg import point_labels as lidarseg_labels
    from .lidarseg import write_labels as write_lidarseg
    from .occ3d import Occ3DLabeller, sample_token
    from .tables import make_token

    timer = StageTimer()
    seconds, stage = timer.seconds, timer

    paths = paths_for(out)
    rng = np.random.default_rng([cfg.seed, index])
    with stage("world"):
        world = build_world(cfg, index, rng)
        grid = nuscenes_occ_grid()
        caster = RayCaster(merge([world.static_mesh, world.backdrop]), threads=threads)
        voxelizer = LabelVoxelizer(world, grid, cfg.fill)
        occ3d = Occ3DLabeller(world, cfg.fill) if cfg.occ3d else None
    dirs, ring = lidar_ray_directions()
    cams = make_cameras(cfg.image_width, cfg.image_height)
    rays = {c.channel: pixel_rays(c) for c in cams}
    l2e = lidar_to_ego()
    log = log_name(cfg, index)
    base = BASE_TIMESTAMP + index * 3_600_000_000

    def ts(t: float) -> int:
        return base + int(round(t * 1e6))

    offset = global_offset(world)
    agent_categories = {int(a.instance_id.split("-")[-1]): a.category for a in world.agents}

    def ego_record(t: float):
        E = world.ego.pose(t)
        return tuple(float(v) for v in E[:3, 3] + offset), tuple(float(v) for v in matrix_to_quaternion(E[:3, :3]))

    def dynamic(t: float):
        return merge(a.mesh.transformed(a.pose(t)) for a in world.agents)

    def lidar_file(t: float, key: bool):
        folder = "samples" if key else "sweeps"
        name = f"{log}__{LIDAR_CHANNEL}__{ts(t)}.pcd.bin"
        rel = f"{folder}/{LIDAR_CHANNEL}/{name}"
        lidar_to_global = world.ego.pose(t) @ l2e
        with stage("lidar ray casting"):
            sweep = cast_lidar(
                caster,
                lidar_to_global,
                dirs,
                ring,
                dynamic(t),
                world.noise_rate,
                cfg.ego_returns,
                rng,
                GHOST_RATE[world.weather],
            )
        with stage("writing files"):
            write_bytes_atomic(paths.dataroot / rel, sweep.points.astype("<f4").tobytes())
            npy_atomic(paths.truth / "lidar" / f"{name}.npy", np.stack([sweep.flags, sweep.cls, sweep.effect], axis=1))
        et, er = ego_record(t)
        return SampleDataRecord(LIDAR_CHANNEL, ts(t), rel, key, et, er), sweep, lidar_to_global

    samples: List[SampleRecord] = []
    sweeps: Dict[str, List[SampleDataRecord]] = {LIDAR_CHANNEL: []}
    truth_frames = []
    for k in range(cfg.frames):
        t_key = cfg.sweeps * SWEEP_INTERVAL + k * KEYFRAME_INTERVAL
        seen_by_lidar = []  # (lidar -> global, real returns) of the keyframe and its sweeps, for Occ3D's mask
        for j in range(cfg.sweeps, 0, -1):
            rec, swept, to_global = lidar_file(t_key - j * SWEEP_INTERVAL, key=False)
            sweeps[LIDAR_CHANNEL].append(rec)
            if occ3d is not None:
                seen_by_lidar.append((to_global, swept.points[swept.flags == 0, :3]))
        lidar_rec, sweep, lidar_to_global = lidar_file(t_key, key=True)
        with stage("writing files"):
            write_lidarseg(
                paths.dataroot,
                cfg.version,
                make_token(cfg.seed, "sample_data", scene_name(index), LIDAR_CHANNEL, ts(t_key)),
                lidarseg_labels(sweep.flags, sweep.cls, sweep.instance, agent_categories),
            )
        if occ3d is not None:
            seen_by_lidar.append((lidar_to_global, sweep.points[sweep.flags == 0, :3]))
        seen_by_cameras = []
        key_data = {LIDAR_CHANNEL: lidar_rec}
        dyn = dynamic(t_key)
        E = world.ego.pose(t_key)
        for cam in cams:
            with stage("camera rendering"):
                image = render_camera(
                    caster,
                    cam,
                    E @ cam.sensor_to_ego,
                    rays[cam.channel],
                    dyn,
                    world.lighting,
                    world.sun_direction,
                    rng,
                    world.sky,
                )
            if occ3d is not None:
                seen_by_cameras.append((E @ cam.sensor_to_ego, cam.intrinsic, image.depth))
            stem = f"{log}__{cam.channel}__{ts(t_key)}"
            rel = f"samples/{cam.channel}/{stem}.jpg"
            with stage("writing files"):
                imwrite_atomic(
                    paths.dataroot / rel, image.rgb[:, :, ::-1], [1, cfg.jpeg_quality]
                )  # cv2.IMWRITE_JPEG_QUALITY
                imwrite_atomic(paths.truth / "cameras" / cam.channel / f"{stem}_class.png", image.cls)
                depth_cm = np.clip(np.round(image.depth * 100.0), 0, 65535).astype(np.uint16)
                imwrite_atomic(paths.truth / "cameras" / cam.channel / f"{stem}_depth.png", depth_cm)
            et, er = ego_record(t_key)
            key_data[cam.channel] = SampleDataRecord(cam.channel, ts(t_key), rel, True, et, er, cam.width, cam.height)
        with stage("labels"):
            labels = voxelizer.labels(t_key, lidar_to_global)
            save_occupancy(paths.occ_root / "samples" / (os.path.basename(lidar_rec.filename) + ".npy"), labels)
        if occ3d is not None:
            with stage("occ3d labels"):
                occ3d.write(
                    out,
                    scene_name(index),
                    sample_token(cfg.seed, scene_name(index), ts(t_key)),
                    occ3d.semantics(t_key, E),
                    occ3d.lidar_mask(E, seen_by_lidar),
                    occ3d.camera_mask(E, seen_by_cameras),
                )
        boxes = []
        ego_xy = E[:2, 3]
        for a in world.agents:
            c = a.center(t_key)
            if np.hypot(*(c[:2] - ego_xy)) > ANNOTATION_RANGE:
                continue
            n_pts = int(np.sum(sweep.instance == int(a.instance_id.split("-")[-1])))
            l, w, h = (float(v) for v in a.size_lwh)
            boxes.append(
                BoxRecord(
                    a.instance_id,
                    a.category,
                    tuple(float(v) for v in c + offset),
                    (w, l, h),
                    tuple(float(v) for v in yaw_to_quaternion(a.yaw)),
                    n_pts,
                    a.attribute or None,
                )
            )
        samples.append(SampleRecord(ts(t_key), key_data, boxes))
        counts = np.bincount(labels.ravel(), minlength=256)
        truth_frames.append(
            {
                "lidar": os.path.basename(lidar_rec.filename),
                "label_counts": {int(c): int(n) for c, n in enumerate(counts[1:17], 1) if n},
            }
        )
        if progress:
            progress()
    location = f"synth-town-{cfg.seed:03d}-{index:04d}"
    with stage("writing files"):
        _map_mask(world, paths.dataroot / "maps" / f"{location}.png")
    scene = SceneRecord(
        scene_name(index),
        f"synthetic {world.flavour}-target street, {world.lighting}, {world.weather}",
        location,
        log.split("-", 1)[1][:10],
        f"synth-{cfg.seed:03d}",
        samples,
        sweeps,
    )
    truth = {
        "name": scene.name,
        "lighting": world.lighting,
        "sky": world.sky.to_dict(),
        "weather": world.weather,
        "flavour": world.flavour,
        "noise_rate": world.noise_rate,
        "agents": len(world.agents),
        "static_triangles": world.static_mesh.num_triangles,
        "notes": world.notes,
        "frames": truth_frames,
    }
    return scene, truth, dict(seconds)


def generate(cfg: SynthConfig, out: Path, overwrite: bool = False, show_progress: bool = True) -> dict:
    """Generate the whole dataset; returns a summary dict (also the content of ``synth_config.json``)."""
    from tqdm import tqdm

    from .lidarseg import write_table as write_lidarseg_table
    from .tables import write_tables

    out = Path(out)
    prepare_output(out, overwrite, "nuscenes")
    paths = paths_for(out)
    bar = tqdm(total=cfg.scenes * cfg.frames, unit="frame", desc="synth", disable=not show_progress, dynamic_ncols=True)
    results: List[Tuple[SceneRecord, dict, Dict[str, float]]] = run_scenes(
        generate_scene, cfg, out, cfg.scenes, cfg.workers, bar, cfg.scenes * cfg.frames
    )
    bar.close()
    scenes = [results[i][0] for i in range(cfg.scenes)]
    truths = [results[i][1] for i in range(cfg.scenes)]
    seconds: Dict[str, float] = defaultdict(float)
    for i in range(cfg.scenes):
        for k, v in results[i][2].items():
            seconds[k] += v
    cams = make_cameras(cfg.image_width, cfg.image_height)
    maps = [MapRecord(s.location, f"maps/{s.location}.png") for s in scenes]
    n_val = cfg.val_scenes
    names = [s.name for s in scenes]
    splits = {
        "train": names[: len(names) - n_val] if n_val else names,
        "val": names[len(names) - n_val :] if n_val else [],
    }
    t0 = time.perf_counter()
    counts = write_tables(paths.dataroot, cfg.version, scenes, calibrations(cams), maps, splits, seed=cfg.seed)
    counts["lidarseg"] = write_lidarseg_table(paths.dataroot, cfg.version, scenes, cfg.seed)
    write_text_atomic(paths.truth / "scenes.json", json.dumps(truths, indent=1, sort_keys=True))
    if cfg.occ3d:
        from .occ3d import OCC3D_DIR, write_annotations

        write_annotations(out, scenes, calibrations(cams), splits, cfg.seed)
    seconds["tables"] += time.perf_counter() - t0
    summary = {
        "config": cfg.to_dict(),
        "tables": counts,
        "splits": splits,
        "dataroot": "nuscenes",
        "occ_root": "occupancy",
        "ground_truth": "ground_truth",
        "camera_channels": list(CAMERA_CHANNELS),
    }
    if cfg.occ3d:
        summary["occ3d_root"] = OCC3D_DIR
    write_text_atomic(out / CONFIG_FILE, json.dumps(summary, indent=1, sort_keys=True))
    summary["seconds_by_stage"] = dict(seconds)  # cpu-seconds summed over workers; not written (not deterministic)
    return summary
