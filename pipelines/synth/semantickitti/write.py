"""Generate the synthetic street world in the SemanticKITTI semantic-scene-completion layout.

Output, under ``out``:

    semantickitti/                      the dataset root, as SemanticKITTI lays it out
      sequences/XX/velodyne/NNNNNN.bin  float32 x, y, z, remission (0..1), velodyne frame, one per 0.1 s
      sequences/XX/image_2/NNNNNN.png   the left colour camera, RGB, one per scan
      sequences/XX/calib.txt            P0..P3 (3 x 4), Tr (velodyne -> camera 0, 3 x 4)
      sequences/XX/poses.txt            per scan: camera 0 in scan 0's camera-0 frame (3 x 4, row-major)
      sequences/XX/times.txt            per scan: seconds since the first scan
      sequences/XX/voxels/NNNNNN.bin    every 5th scan: input occupancy from the scan (bit-packed)
      sequences/XX/voxels/NNNNNN.label  uint16 raw ids        } train / val sequences only,
      sequences/XX/voxels/NNNNNN.invalid   never observed      } as in the SemanticKITTI test set
      sequences/XX/voxels/NNNNNN.occluded  not seen this scan  }
      splits.json                       {"train": [...], "val": [...], "test": [...]} sequence names
    semantickitti_truth/sequences/XX/   what no real dataset has:
      image_2/NNNNNN_class.png          uint8 raw id per pixel (0 = sky: nothing hit)
      image_2/NNNNNN_depth.png          uint16 z-depth in centimetres (0 = sky)
      velodyne/NNNNNN.npy               (N, 3) uint8 per point: flag (0 real, 1 injected spurious
                                        return, 2 ego body), the raw id of the surface hit (0: none) and
                                        the effect that injected it (1 clutter, 2 mirror ghost)
      voxels/NNNNNN.{label,invalid,occluded}   test sequences only: the labels the benchmark withholds
      truth.json                        flavour, lighting, weather, noise rate, ego speed, per labelled
                                        frame the count of voxels per raw id
    semantickitti_synth.json            the config; written last, so its presence means the run finished

Sequence XX is scene XX of the world generator, from the same random stream (seed, scene index) as
the nuScenes layout's scene, so the bytes do not depend on the number of workers. Classes: the table
in world.py. Voxel semantics and the observation approximation: pipelines/synth/visibility.py.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from tacocc.grid import semantickitti_grid
from tacocc.io import write_bytes_atomic, write_text_atomic
from tacocc.semantickitti import format_calib, write_packed, write_raw_label

from .. import meshes as M
from ..files import imwrite_atomic, npy_atomic
from ..lidar_effects import GHOST_RATE
from ..scene_pool import LAYOUT_OUTPUTS, StageTimer, prepare_output, run_scenes
from ..world import build_world
from .config import SCAN_INTERVAL, SCANS_PER_FRAME, KittiSynthConfig, scan_name, sequence_name
from .rig import KittiPoses, calib_matrices, camera2, hdl64_ray_directions
from .world import NUSCENES_TO_RAW, POLE, TRAFFIC_SIGN, TRUNK, kitti_world

(KITTI_DIR, TRUTH_DIR), CONFIG_FILE = LAYOUT_OUTPUTS["semantickitti"]


def _matrix_line(T: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in np.asarray(T)[:3, :4].reshape(-1))


def generate_sequence(
    cfg: KittiSynthConfig, index: int, out: Path, threads: int = 0, progress: Optional[Callable[[], None]] = None
) -> Tuple[dict, Dict[str, float]]:
    """Write one sequence; returns its hidden-truth summary and seconds per stage."""
    from ..render import RayCaster, pixel_rays, render_camera
    from ..visibility import ObservationGrid, observed_voxels, occupied_voxels
    from .labels import KittiLabeler, region_of
    from .lidar import cast_hdl64

    timer = StageTimer()
    seconds, stage = timer.seconds, timer

    tick = progress or (lambda: None)
    seq = sequence_name(index)
    root = Path(out) / KITTI_DIR / "sequences" / seq
    truth_root = Path(out) / TRUTH_DIR / "sequences" / seq
    is_test = cfg.split_of(index) == "test"
    rng = np.random.default_rng([cfg.seed, index])  # the nuScenes layout's stream: the same kind of street
    with stage("world"):
        world = build_world(cfg.world_config(), index, rng)
        kw = kitti_world(world)
        caster = RayCaster(M.merge([kw.static_mesh, kw.backdrop]), threads=threads)
    grid = semantickitti_grid()
    poses = KittiPoses(world.ego.pose)
    cam = camera2(cfg.image_width, cfg.image_height)
    rays = pixel_rays(cam)
    dirs, ring = hdl64_ray_directions(cfg.azimuth_step_deg)
    P, Tr = calib_matrices(cfg.image_width, cfg.image_height)
    write_text_atomic(root / "calib.txt", format_calib(P, Tr))

    times = [s * SCAN_INTERVAL for s in range(cfg.scans)]
    labelled: List[Tuple[int, float, np.ndarray, np.ndarray]] = []  # (scan, t, velo_to_world, (N, 3) points)
    for s, t in enumerate(times):
        name = scan_name(s)
        V = poses.velodyne_to_world(t)
        dyn = kw.dynamic(t)
        with stage("lidar ray casting"):
            scan = cast_hdl64(
                caster, V, dirs, ring, dyn, world.noise_rate, cfg.ego_returns, rng, GHOST_RATE[world.weather]
            )
        with stage("camera rendering"):
            image = render_camera(
                caster,
                cam,
                world.ego.pose(t) @ cam.sensor_to_ego,
                rays,
                dyn,
                world.lighting,
                world.sun_direction,
                rng,
                world.sky,
            )
        with stage("writing files"):
            write_bytes_atomic(root / "velodyne" / f"{name}.bin", scan.points.astype("<f4").tobytes())
            npy_atomic(truth_root / "velodyne" / f"{name}.npy", np.stack([scan.flags, scan.raw, scan.effect], axis=1))
            imwrite_atomic(root / "image_2" / f"{name}.png", image.rgb[:, :, ::-1])
            cls = np.where(image.cls == 255, 0, image.cls).astype(np.uint8)  # raw 0 'unlabeled' for the sky
            imwrite_atomic(truth_root / "image_2" / f"{name}_class.png", cls)
            depth_cm = np.clip(np.round(image.depth * 100.0), 0, 65535).astype(np.uint16)
            imwrite_atomic(truth_root / "image_2" / f"{name}_depth.png", depth_cm)
        if s % SCANS_PER_FRAME == 0:
            labelled.append((s, t, V, scan.points[:, :3].astype(np.float64)))
        tick()
    write_text_atomic(root / "poses.txt", "".join(_matrix_line(poses.camera0_pose(t)) + "\n" for t in times))
    write_text_atomic(root / "times.txt", "".join(f"{t:.6e}\n" for t in times))

    with stage("labels"):
        region = region_of(grid, [V for _, _, V, _ in labelled])
        labeler = KittiLabeler(kw, grid, cfg.fill, region)
    with stage("visibility"):
        seen = ObservationGrid(*region)
        for _, _, V, pts in labelled:
            seen.mark(V[:3, 3], pts @ V[:3, :3].T + V[:3, 3])
    label_root = (truth_root if is_test else root) / "voxels"
    frames = []
    for s, t, V, pts in labelled:
        name = scan_name(s)
        with stage("labels"):
            labels = labeler.labels(t, V)
        with stage("visibility"):
            current = observed_voxels(np.zeros(3), pts, grid)
            invalid = ~(seen.observed(grid, V) | current)
        with stage("writing files"):
            write_packed(root / "voxels" / f"{name}.bin", occupied_voxels(pts, grid))
            write_raw_label(label_root / f"{name}.label", labels)
            write_packed(label_root / f"{name}.invalid", invalid)
            write_packed(label_root / f"{name}.occluded", ~current)
        ids, counts = np.unique(labels, return_counts=True)
        frames.append(
            {
                "scan": name,
                "label_counts": {int(i): int(n) for i, n in zip(ids, counts) if i},
                "invalid": int(invalid.sum()),
                "occluded": int((~current).sum()),
            }
        )
        tick()
    truth = {
        "sequence": seq,
        "split": cfg.split_of(index),
        "lighting": world.lighting,
        "sky": world.sky.to_dict(),
        "weather": world.weather,
        "flavour": world.flavour,
        "noise_rate": world.noise_rate,
        "ego_speed": world.ego.speed,
        "agents": len(world.agents),
        "scans": cfg.scans,
        "notes": world.notes,
        "frames": frames,
    }
    write_text_atomic(truth_root / "truth.json", json.dumps(truth, indent=1, sort_keys=True))
    return truth, dict(seconds)


def class_table() -> dict:
    """The nuScenes-Occupancy -> raw SemanticKITTI table this layout uses (written with the config)."""
    return {
        "nuscenes_to_raw": dict(NUSCENES_TO_RAW),
        "tree_trunk": TRUNK,
        "pole": POLE,
        "sign_panel": TRAFFIC_SIGN,
        "moving_bicycle": 31,
        "moving_motorcycle": 32,
        "empty": 0,
    }


def generate(cfg: KittiSynthConfig, out: Path, overwrite: bool = False, show_progress: bool = True) -> dict:
    """Generate the whole dataset; returns a summary dict (also the content of ``semantickitti_synth.json``)."""
    from tqdm import tqdm

    out = Path(out)
    prepare_output(out, overwrite, "semantickitti")
    per_scene = cfg.scans + cfg.frames  # ticks: every scan rendered, every labelled frame voxelized
    bar = tqdm(
        total=cfg.scenes * per_scene,
        unit="step",
        desc="synth semantickitti",
        disable=not show_progress,
        dynamic_ncols=True,
    )
    results: List[Tuple[dict, Dict[str, float]]] = run_scenes(
        generate_sequence, cfg, out, cfg.scenes, cfg.workers, bar, cfg.scenes * per_scene
    )
    bar.close()
    seconds: Dict[str, float] = defaultdict(float)
    for i in range(cfg.scenes):
        for k, v in results[i][1].items():
            seconds[k] += v
    splits = cfg.splits()
    write_text_atomic(out / KITTI_DIR / "splits.json", json.dumps(splits, indent=1))
    summary = {
        "layout": "semantickitti",
        "config": cfg.to_dict(),
        "splits": splits,
        "root": KITTI_DIR,
        "ground_truth": TRUTH_DIR,
        "scans_per_sequence": cfg.scans,
        "labelled_every": SCANS_PER_FRAME,
        "classes": class_table(),
    }
    write_text_atomic(out / CONFIG_FILE, json.dumps(summary, indent=1, sort_keys=True))
    summary["seconds_by_stage"] = dict(seconds)  # cpu-seconds summed over workers; not written (not deterministic)
    return summary
