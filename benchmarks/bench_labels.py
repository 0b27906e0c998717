"""Benchmark: `tacocc-prep labels` on held-out synthetic scenes, its quality, visibility masks and speed.

- quality: the labels of every keyframe scored with `tacocc-eval`'s metric (eval/metrics.py: one confusion
  matrix over the split, voxels the truth marks 255 left out, geometry IoU and the mean IoU of classes
  1..16; our noise voxels count as free) against the world's own labels, both as the generator writes
  them (``--fill objects``: agents, trees and poles solid) and as surfaces only (``--fill none``, what a
  surface reconstruction can give; rebuilt from the same world). Beside the default: the baselines (the
  aggregated points voxelized without a mesh; the keyframes only, no sweeps; a single scan, each
  keyframe's own points with their lidarseg classes) and each switch off on its own;
- visibility: the ``--visibility`` masks against the world's ray casting (pipelines/synth/nuscenes/occ3d.py
  on the label grid: the real returns of the keyframe and its 9 sweeps for the lidar mask; the rendered
  depth of the six cameras for the camera mask, a test of each voxel centre against the surface each
  pixel shows), beside the keyframe's rays alone, the camera frusta without occlusion, and our camera
  mask computed from the world's own labels (the same rule with exact occupancy: what is left between it
  and the depth test is the two implementations, not our labels);
- speed: one scene of ``--speed-frames`` keyframes with 9 sweeps between them, one process on this
  machine, per stage, in a fresh process with its peak memory; beside it, SurroundOcc's way on the same
  CPU (every keyframe reconstructed again from its whole crop at depth 10) measured on a few keyframes.

    python benchmarks/bench_labels.py [--scenes 2 --frames 20 --seed 11 --speed-frames 40 --figure PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from tacocc.classes import SEMANTIC_CLASSES  # noqa: E402
from tacocc.grid import nuscenes_occ_grid  # noqa: E402
from tacocc.occupancy import load_occupancy  # noqa: E402
from tacocc_eval.metrics import ConfusionAccumulator, ConfusionCoder, scores  # noqa: E402
from tacocc_prep.labels.config import LabelConfig  # noqa: E402

GRID = nuscenes_occ_grid()
VARIANTS = [  # (name, LabelConfig changes)
    ("tacocc-prep labels (default)", {}),
    ("baseline: aggregated points, no mesh (--no-mesh)", {"mesh": False}),
    ("baseline: keyframes only (--sweeps 0)", {"sweeps": 0}),
    ("no ground fill (--no-ground-fill)", {"ground_fill": False}),
    ("no mirrored objects (--no-mirror)", {"mirror_objects": False}),
    ("boxes as annotated (--box-scale 1 --box-drop 0)", {"box_scale": 1.0, "box_drop": 0.0}),
    ("SurroundOcc's steps only (no fill, no mirror)", {"ground_fill": False, "mirror_objects": False}),
]


def _synth(out: Path, scenes: int, frames: int, seed: int, image: str, val: int) -> Path:
    from tacocc_prep.cli import main

    args = [
        "synth",
        "--out",
        str(out),
        "--scenes",
        str(scenes),
        "--frames",
        str(frames),
        "--seed",
        str(seed),
        "--image-size",
        image,
        "--val-scenes",
        str(val),
        "--workers",
        str(min(2, scenes)),
        "--quiet",
    ]
    assert main(args) == 0
    return out


def _tasks(dataroot: Path, out: Path, cameras: bool):
    from tacocc_prep.labels.scene_reader import build_scene_tasks, open_tables, read_lidarseg_table
    from tacocc_prep.nuscenes_reader import read_splits

    nusc = open_tables(dataroot, "v1.0-trainval")
    return nusc, build_scene_tasks(
        nusc,
        read_splits(dataroot, "v1.0-trainval"),
        None,
        None,
        out,
        read_lidarseg_table(dataroot, "v1.0-trainval"),
        nusc.lidarseg_idx2name_mapping,
        cameras,
    )


def world_labels(world_dir: Path, fill: str) -> dict:
    """{label file name: (200, 200, 16) labels} of the world rebuilt with another ``--fill``."""
    from tacocc_prep.synth.config import SynthConfig
    from tacocc_prep.synth.nuscenes.labels import LabelVoxelizer
    from tacocc_prep.synth.nuscenes.rig import lidar_to_ego
    from tacocc_prep.synth.nuscenes.write import log_name
    from tacocc_prep.synth.world import KEYFRAME_INTERVAL, SWEEP_INTERVAL, build_world

    doc = json.loads((world_dir / "synth_config.json").read_text())["config"]
    cfg = SynthConfig(**{k: v for k, v in doc.items() if k in SynthConfig.__dataclass_fields__})
    files = sorted(p.name for p in (world_dir / "occupancy" / "samples").glob("*.npy"))
    out = {}
    for i in range(cfg.scenes):
        world = build_world(cfg, i, np.random.default_rng([cfg.seed, i]))  # the generator's own stream
        vox = LabelVoxelizer(world, GRID, fill)
        names = sorted(
            (n for n in files if n.startswith(log_name(cfg, i) + "__")),
            key=lambda n: int(n.split("__")[-1].split(".")[0]),
        )
        for k, name in enumerate(names):
            t = cfg.sweeps * SWEEP_INTERVAL + k * KEYFRAME_INTERVAL
            out[name] = vox.labels(t, world.ego.pose(t) @ lidar_to_ego())
    return out


def score(pred_dir: Path, truth: dict):
    acc, coder = ConfusionAccumulator(), ConfusionCoder()
    for name, gt in truth.items():
        path = pred_dir / "samples" / name
        pred = load_occupancy(path, GRID) if path.is_file() else np.zeros(GRID.shape, np.uint8)
        pred[pred == 255] = 0
        acc.add(coder.count(coder.base(gt), pred))
    return scores(acc.matrix[0])


def single_scan(tasks, out: Path, cfg: LabelConfig) -> None:
    """The single-scan baseline: each keyframe's own points (ego and near returns dropped) voxelized with
    the class of their lidarseg label (the most frequent in a voxel)."""
    from tacocc.occupancy import save_occupancy
    from tacocc_prep.labels.aggregate import ego_filter, read_lidarseg
    from tacocc_prep.lidar import read_pcd_bin

    for task in tasks:
        for k in task.keyframes:
            f = task.frames[k.frame]
            pts = read_pcd_bin(f.path)[:, :3].astype(np.float64)
            cls = read_lidarseg(f.lidarseg_path, len(pts), task.lidarseg_lut, k.sample_token)
            keep = ego_filter(pts, f.sensor_to_ego, cfg)
            idx = GRID.world_to_index(pts[keep])
            ok = GRID.contains_index(idx)
            lin = np.ravel_multi_index(idx[ok].T, GRID.shape)
            votes = np.zeros((GRID.num_voxels, 17), np.int32)
            np.add.at(votes, (lin, cls[keep][ok].astype(np.int64)), 1)
            dense = np.zeros(GRID.num_voxels, np.uint8)
            hit = votes.sum(1) > 0
            dense[hit] = votes[hit].argmax(1)
            dense[hit & (dense == 0)] = 255
            save_occupancy(out / "samples" / Path(k.label_path).name, dense.reshape(GRID.shape))


def _mask_scores(ours: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(intersection, ours, truth) voxel counts."""
    return np.array([(ours & truth).sum(), ours.sum(), truth.sum()], np.int64)


def frustum_cells(cameras, lidar_to_global: np.ndarray) -> np.ndarray:
    """The baseline: every voxel whose centre projects into a camera's image (no occlusion)."""
    from tacocc.geometry import invert_transform

    centres = GRID.centers().reshape(-1, 3)
    seen = np.zeros(len(centres), bool)
    for cam_to_global, K, w, h in cameras:
        Ti = invert_transform(invert_transform(lidar_to_global) @ cam_to_global)
        p = centres @ Ti[:3, :3].T + Ti[:3, 3]
        z = np.maximum(p[:, 2], 1e-9)
        u, v = K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]
        seen |= (p[:, 2] > 0.1) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return seen.reshape(GRID.shape)


def visibility(world_dir: Path, nusc, tasks, labels_dir: Path, truth_objects: dict) -> dict:
    """Pooled (IoU, precision, recall) of each mask against the world's ray casting."""
    import cv2

    from tacocc_prep.labels.visibility import cameras_visible, read_visibility
    from tacocc_prep.synth.nuscenes.occ3d import Occ3DLabeller

    world = Occ3DLabeller.__new__(Occ3DLabeller)
    world.grid = GRID
    names = (
        "lidar: ours (keyframe and 9 sweeps) / world",
        "lidar baseline: the keyframe alone / world",
        "camera: ours / world (depth test)",
        "camera: ours on the world's labels / world (depth test)",
        "camera baseline: frusta, no occlusion / world (depth test)",
        "camera: ours / ours on the world's labels",
    )
    rows = {k: np.zeros(3, np.int64) for k in names}
    for task in tasks:
        for k in task.keyframes:
            f = task.frames[k.frame]
            l2g = f.ego_to_global @ f.sensor_to_ego
            sweeps = []
            for g in task.frames[max(0, k.frame - 9) : k.frame + 1]:
                name = Path(g.path).name
                pts = np.fromfile(g.path, np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
                flags = np.load(world_dir / "ground_truth" / "lidar" / f"{name}.npy")[:, 0]
                sweeps.append((g.ego_to_global @ g.sensor_to_ego, pts[flags == 0]))
            truth_lidar = world.lidar_mask(l2g, sweeps)
            cams, cams_walk = [], []
            for c in k.cameras:
                stem = Path(c.path).stem
                depth = cv2.imread(
                    str(world_dir / "ground_truth" / "cameras" / c.channel / f"{stem}_depth.png"), cv2.IMREAD_UNCHANGED
                )
                cams.append((c.ego_to_global @ c.sensor_to_ego, c.intrinsic, depth.astype(np.float64) / 100.0))
                cams_walk.append((c.ego_to_global @ c.sensor_to_ego, c.intrinsic, c.width, c.height))
            truth_camera = world.camera_mask(l2g, cams)
            ours_lidar, ours_camera = read_visibility(Path(k.visibility_path))
            key_only = world.lidar_mask(l2g, sweeps[-1:])
            world_occ = truth_objects[Path(k.label_path).name] > 0
            walk_world = cameras_visible(cams_walk, l2g, world_occ, GRID)
            frusta = frustum_cells(cams_walk, l2g)
            for name, ours, truth in zip(
                names,
                (ours_lidar, key_only, ours_camera, walk_world, frusta, ours_camera),
                (truth_lidar, truth_lidar, truth_camera, truth_camera, truth_camera, walk_world),
            ):
                rows[name] += _mask_scores(ours, truth)
    return {k: (v[0] / (v[1] + v[2] - v[0]), v[0] / v[1], v[0] / v[2]) for k, v in rows.items()}


def _speed_worker(dataroot: str, out: str, visibility: bool, queue) -> None:
    from memory import peak_rss_mib  # benchmarks/memory.py

    from tacocc_prep.labels.run import run_labels

    def job():
        t0 = time.perf_counter()
        nusc, tasks = _tasks(Path(dataroot), Path(out), visibility)
        read = time.perf_counter() - t0
        run = run_labels(
            tasks, replace(LabelConfig(), visibility=visibility), Path(out), {}, workers=1, show_progress=False
        )
        return read, time.perf_counter() - t0, dict(run.stage_seconds), len(tasks[0].frames)

    peak, (read, wall, stages, files) = peak_rss_mib(job)
    queue.put((read, wall, stages, peak, files))


def surroundocc_per_keyframe(tasks, keyframes: int) -> float:
    """Seconds per keyframe of SurroundOcc's reconstruction on this CPU: the scene aggregated as here, then
    for each keyframe its whole crop (every static point and the placed objects' points in the grid, no
    thinning) with normals from 20 neighbours turned to the sensor, Poisson at depth 10 (its config.yaml)
    on every core, its vertices voxelized and labelled by the nearest labelled point."""
    from scipy.spatial import cKDTree

    from tacocc.geometry import invert_transform
    from tacocc_prep.labels.aggregate import aggregate_scene
    from tacocc_prep.labels.boxes import boxes_at
    from tacocc_prep.labels.keyframe import occupied, place_objects
    from tacocc_prep.open3d_import import import_open3d

    o3d = import_open3d()
    task = tasks[0]
    cfg = LabelConfig()
    clouds = aggregate_scene(task.frames, task.annotations, task.lidarseg_lut, cfg)
    times = []
    for k in task.keyframes[len(task.keyframes) // 2 : len(task.keyframes) // 2 + keyframes]:
        t0 = time.perf_counter()
        f = task.frames[k.frame]
        g2l = invert_transform(f.ego_to_global @ f.sensor_to_ego)
        boxes = boxes_at(task.annotations, f.sample_index, f.timestamp, True)
        objs = [p for _, p in place_objects(clouds.objects, boxes, cfg.box_scale, cfg.box_drop)]
        pts = np.concatenate([clouds.static] + objs) @ g2l[:3, :3].T + g2l[:3, 3]
        pts = pts[GRID.contains_points(pts)]
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
        pcd.orient_normals_towards_camera_location()
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=10, n_threads=-1)
        dens = np.asarray(dens)
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, 0.1))
        lin = occupied(np.asarray(mesh.vertices), GRID)
        centres = GRID.index_to_world(np.stack(np.unravel_index(lin, GRID.shape), 1))
        lab = clouds.labelled @ g2l[:3, :3].T + g2l[:3, 3]
        cKDTree(lab[GRID.contains_points(lab)]).query(centres, k=1, workers=-1)
        times.append(time.perf_counter() - t0)
    return float(np.mean(times))


def _table(rows, header):
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(widths[0]) if i == 0 else str(c).rjust(widths[i]) for i, c in enumerate(r))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--scenes", type=int, default=2, help="held-out scenes for the quality rows (large- and small-target)"
    )
    ap.add_argument("--frames", type=int, default=20, help="keyframes per quality scene")
    ap.add_argument("--seed", type=int, default=11, help="a seed nothing was tuned on")
    ap.add_argument("--image-size", default="320x180")
    ap.add_argument("--speed-frames", type=int, default=40, help="keyframes of the speed scene (0: no speed rows)")
    ap.add_argument("--surroundocc-keyframes", type=int, default=2, help="keyframes of the SurroundOcc-way timing")
    ap.add_argument(
        "--figure", type=Path, default=None, help="write a bird's-eye-view figure (world, ours, no mesh) here"
    )
    ap.add_argument("--keep", type=Path, default=None, help="work here and keep it (default: a temporary folder)")
    args = ap.parse_args()
    from tacocc_prep.labels.run import run_labels

    tmp = args.keep or Path(tempfile.mkdtemp(prefix="bench_labels_"))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        world = _synth(tmp / "world", args.scenes, args.frames, args.seed, args.image_size, 1)
        synth_s = time.perf_counter() - t0
        truth = {"objects": world_labels(world, "objects"), "none": world_labels(world, "none")}
        for name, lab in truth["objects"].items():  # the rebuilt world is the written one
            assert np.array_equal(lab, load_occupancy(world / "occupancy" / "samples" / name, GRID)), name
        nusc, tasks = _tasks(world / "nuscenes", tmp / "labels_0", True)
        quality, per_class, walls = [], None, {}
        for i, (name, change) in enumerate(VARIANTS):
            out = tmp / f"labels_{i}"
            cfg = replace(LabelConfig(), visibility=(i == 0), **change)
            _, tasks_i = (nusc, tasks) if i == 0 else _tasks(world / "nuscenes", out, False)
            t0 = time.perf_counter()
            run_labels(tasks_i, cfg, out, {}, workers=2, show_progress=False)
            walls[name] = time.perf_counter() - t0
            s_obj, s_none = score(out, truth["objects"]), score(out, truth["none"])
            quality.append((name, s_obj, s_none))
            if i == 0:
                per_class = (s_obj, s_none)
        single = tmp / "single_scan"
        single_scan(tasks, single, LabelConfig())
        quality.insert(
            3,
            (
                "baseline: a single scan (the keyframe's points)",
                score(single, truth["objects"]),
                score(single, truth["none"]),
            ),
        )
        vis = visibility(world, nusc, tasks, tmp / "labels_0", truth["objects"])
        if args.figure:
            from tacocc_eval.figures import save_bev

            name = sorted(truth["objects"])[len(truth["objects"]) // 4]
            save_bev(
                args.figure,
                name.split("__")[-1][:-8],
                truth["objects"][name],
                {
                    "world, surfaces only (--fill none)": truth["none"][name],
                    "tacocc-prep labels": load_occupancy(tmp / "labels_0" / "samples" / name, GRID),
                    "--no-mesh": load_occupancy(tmp / "labels_1" / "samples" / name, GRID),
                    "a single scan": load_occupancy(single / "samples" / name, GRID),
                },
                extent=(-50, 50, -50, 50),
            )

        speed = None
        if args.speed_frames:
            from memory import in_fresh_process  # benchmarks/memory.py

            sworld = _synth(tmp / "speed_world", 1, args.speed_frames, args.seed + 1, "160x90", 0)
            points = np.mean(
                [p.stat().st_size / 20 for p in (sworld / "nuscenes" / "sweeps" / "LIDAR_TOP").glob("*.bin")]
            )
            runs = {}
            for vis_on in (False, True):
                out = tmp / f"speed_{vis_on}"
                runs[vis_on] = in_fresh_process(_speed_worker, str(sworld / "nuscenes"), str(out), vis_on)
            _, stasks = _tasks(sworld / "nuscenes", tmp / "speed_so", False)
            so = surroundocc_per_keyframe(stasks, args.surroundocc_keyframes) if args.surroundocc_keyframes else None
            speed = (runs, so, points)
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)

    keyframes = len(truth["objects"])
    print(
        f"\nquality: {args.scenes} held-out synthetic scenes (seed {args.seed}) x {args.frames} keyframes, 9 sweeps between "
        f"keyframes; scored as tacocc-eval scores (one confusion matrix over {keyframes} keyframes)"
    )
    rows = [
        [
            n,
            f"{100 * a.geometry_iou:.1f}",
            f"{100 * a.miou:.1f}",
            f"{100 * b.geometry_iou:.1f}",
            f"{100 * b.miou:.1f}",
            f"{walls[n]:.0f}" if n in walls else "-",
        ]
        for n, a, b in quality
    ]
    print(
        _table(
            rows, ["labels", "IoU (world)", "mIoU (world)", "IoU (surfaces)", "mIoU (surfaces)", "wall s (2 workers)"]
        )
    )
    print("\n(world: the generator's labels, --fill objects; surfaces: the same world with --fill none)")
    print("\nper class, tacocc-prep labels (default), IoU % against the world / its surfaces:")
    print(
        _table(
            [
                [c, f"{100 * per_class[0].class_iou[i]:.1f}", f"{100 * per_class[1].class_iou[i]:.1f}"]
                for i, c in enumerate(SEMANTIC_CLASSES)
            ],
            ["class", "world", "surfaces"],
        )
    )
    print(f"\nvisibility masks against the world's ray casting ({keyframes} keyframes, pooled voxel counts):")
    print(
        _table(
            [[k, f"{100 * v[0]:.1f}", f"{100 * v[1]:.1f}", f"{100 * v[2]:.1f}"] for k, v in vis.items()],
            ["mask", "IoU %", "precision %", "recall %"],
        )
    )
    print(f"\n(the held-out world took {synth_s:.0f} s to generate; machine: {os.cpu_count()} cpus, shared)")
    if speed is not None:
        runs, so, points = speed
        for vis_on, (read, wall, stages, peak, files) in runs.items():
            print(
                f"\nspeed: one scene of {args.speed_frames} keyframes, {files} lidar files ({points:.0f} points per sweep), "
                f"one process{' with --visibility' if vis_on else ''}: {wall:.1f} s wall "
                f"({wall / args.speed_frames:.2f} s per keyframe), peak memory {peak:.0f} MiB"
            )
            print(
                _table(
                    [["reading the tables (devkit)", f"{read:.1f}"]] + [[k, f"{v:.1f}"] for k, v in stages.items()],
                    ["stage", "s"],
                )
            )
        wall = runs[False][1]
        if so is not None:
            print(
                f"\nSurroundOcc's way on this CPU (the whole crop reconstructed per keyframe at depth 10, every core): "
                f"{so:.1f} s per keyframe against {wall / args.speed_frames:.2f} s here ({so * args.speed_frames / wall:.0f}x), "
                f"measured on {args.surroundocc_keyframes} keyframes"
            )
        trainval = 850 * wall / 32 / 3600
        print(
            f"\nnuScenes trainval (850 scenes of about 40 keyframes and 390 sweeps) at this rate, 32 processes on 32 cores: "
            f"{trainval:.1f} h, if each real scene costs what this one does (SurroundOcc's authors: 10-14 days)"
        )


if __name__ == "__main__":
    main()
