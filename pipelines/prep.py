"""`tacocc-prep nuscenes`: keyframes -> denoised lidar, cameras with sky masks, labels -> Parquet shards.

The run is planned first (which sample goes to which shard, in a fixed order) and the plan is written
beside the shards; then every shard this job owns (``shard % num_shards == shard_index``) that is not
already finished and verified is built and written atomically. Whoever finishes the plan writes the
manifest. A killed run is rerun with the same command and ends with the same bytes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from tacocc.cache.codec import encode_array, encode_columns, encode_jpeg, encode_mask, encode_voxel_mask
from tacocc.cache.manifest import merge_manifest, write_plan
from tacocc.cache.shards import Skipped, finished_shard, write_empty_shard, write_shard
from tacocc.errors import DataError
from tacocc.geometry import invert_transform
from tacocc.grid import GridSpec
from tacocc.labelsets import IGNORE, labelset_by_name
from tacocc.occ3d import from_challenge
from tacocc.occ3d import read_labels as read_occ3d_labels
from tacocc.occupancy import load_occupancy
from tacocc.semantickitti import load_ssc_labels
from tacocc.targets import assign, target_counts

from .cameras import ImageGeometry, camera_matrices, decode_factor, read_image, resize_image
from .lidar import aggregate_refs, denoise, voxelize
from .malloc import reuse_freed_memory
from .nuscenes_reader import SampleTask
from .prep_config import PrepConfig
from .sky import sky_masks
from .sky_evidence import prep_evidence


# --- one sample ------------------------------------------------------------------------------------
def process_sample(task: SampleTask, cfg: PrepConfig) -> Dict[str, object]:
    """One keyframe -> one cache row (a dict keyed by the schema's columns). Raises DataError."""
    grid = GridSpec(tuple(cfg.label_range), tuple(cfg.label_voxel))
    labelset = labelset_by_name(cfg.labelset)
    agg = aggregate_refs(task.sweeps, task.token, cfg.lidar)
    kept = denoise(agg, cfg.lidar)
    points = np.take(agg.points, np.flatnonzero(kept.keep), axis=0)  # as points[keep], 4x faster on (N, 5) rows
    # Labels in the ego frame (Occ3D): denoising needs the sensor at the origin, so points move afterwards,
    # and the row's matrices start from the ego frame (keyframe lidar -> ego is the calibration)
    to_label = task.keyframe.sensor_to_ego if labelset.frame == "ego" else None
    if to_label is not None:
        points = points_in_frame(points, to_label, grid)
    # the float32 points the row stores: the voxels are then the lidar branch's voxels of those points
    points = np.ascontiguousarray(points, dtype=np.float32)
    vox = voxelize(points, cfg.voxel_grid, cfg.max_points_per_voxel)

    smalls, Ks, l2c, l2i, sky_l2c = [], [], [], [], []
    for cam in task.cameras:
        # a JPEG much larger than the target is decoded at 1/r scale when the tables give its size
        r = decode_factor(cam.width, cam.height, cfg.image_width, cfg.image_height) if cam.width > 0 else 1
        rgb = read_image(cam.path, task.token, r)
        if r > 1 and rgb.shape[:2] != (cam.height // r, cam.width // r):  # the file is not the size the tables say
            r, rgb = 1, read_image(cam.path, task.token)
        small, geo = resize_image(rgb, (cfg.image_width, cfg.image_height), cfg.crop)
        geo = ImageGeometry(geo.scale / r, geo.crop_top)  # relative to the file's full size
        K, lidar_to_cam, lidar_to_img = camera_matrices(cam, task.keyframe, geo, (rgb.shape[1] * r, rgb.shape[0] * r))
        smalls.append(small)
        sky_l2c.append(lidar_to_cam)  # the sky's evidence is in the keyframe lidar frame, as agg.points
        if to_label is not None:
            lidar_to_cam, lidar_to_img = (
                lidar_to_cam @ invert_transform(to_label),
                lidar_to_img @ invert_transform(to_label),
            )
        Ks.append(K)
        l2c.append(lidar_to_cam)
        l2i.append(lidar_to_img)
    # Sky masks with what prep knows: the horizon from each camera's calibration, every kept return of
    # the aggregated sweeps, the directions the keyframe's beams passed without a return, and day or
    # night from all the cameras of the moment together
    evidence = prep_evidence(
        agg.points,
        Ks,
        sky_l2c,
        task.keyframe.sensor_to_ego,
        cfg.lidar.ground_z,
        cfg.image_width,
        cfg.image_height,
        surfaces=kept.surface_returns,  # outside the grid too
        from_keyframe=agg.source_file == 0,
        sensor=cfg.lidar.sensor,
    )
    skies = sky_masks(
        smalls,
        cfg.sky,
        horizon_rows=[e.horizon_rows for e in evidence],
        lidar_pixels=[e.lidar_pixels for e in evidence],
        lidar_misses=[e.miss_pixels for e in evidence],
        sources=[c.path for c in task.cameras],
    )
    images = [encode_jpeg(small, cfg.jpeg_quality) for small in smalls]
    masks = [encode_mask(m) for m in skies]

    labels, visibility = _load_labels(task, cfg.labelset, grid)
    if labels is None:  # a test frame: no labels, no tags
        rows, counts, small, large, scene_tag = np.zeros((0, 4), np.int64), np.zeros(256, np.int64), 0, 0, ""
    else:
        occupied = np.argwhere(labels != 0)
        rows = np.concatenate([occupied, labels[tuple(occupied.T)][:, None]], axis=1)
        counts = np.bincount(labels.ravel(), minlength=256)
        small, large = target_counts(labels, labelset=labelset)
        scene_tag = assign(small, large)
    n_cam = len(task.cameras)
    return {
        "sample_token": task.token,
        "scene_token": task.scene_token,
        "scene_name": task.scene_name,
        "split": task.split,
        "labelset": labelset.name,
        "timestamp": task.timestamp,
        "points": encode_columns(points, "<f4"),
        "num_points": len(points),
        "voxel_coords": encode_columns(vox.coords, "<u2"),
        "voxel_counts": encode_array(vox.counts, "<i4"),
        "voxel_features": encode_columns(vox.features[:, :-1], "<f4"),  # the last column is the count
        "num_voxels": len(vox.coords),
        "camera_names": [c.channel for c in task.cameras],
        "images": images,
        "sky_masks": masks,
        "image_size": [cfg.image_height, cfg.image_width],
        "intrinsics": encode_array(np.stack(Ks) if n_cam else np.zeros((0, 3, 3)), "<f4"),
        "lidar_to_camera": encode_array(np.stack(l2c) if n_cam else np.zeros((0, 4, 4)), "<f4"),
        "lidar_to_image": encode_array(np.stack(l2i) if n_cam else np.zeros((0, 4, 4)), "<f4"),
        "lidar_to_ego": encode_array(task.keyframe.sensor_to_ego if to_label is None else np.eye(4), "<f4"),
        "ego_to_global": encode_array(task.keyframe.ego_to_global, "<f8"),
        "has_labels": labels is not None,
        "labels": encode_array(rows, "<u2"),
        "num_labels": len(rows),
        "label_shape": list(grid.shape),
        "label_counts": [int(c) for c in counts[: labelset.num_classes]] + [int(counts[IGNORE])],
        "mask_lidar": encode_voxel_mask(visibility["mask_lidar"]) if visibility else b"",
        "mask_camera": encode_voxel_mask(visibility["mask_camera"]) if visibility else b"",
        "small_target_objects": small,
        "large_target_objects": large,
        "target_scene": scene_tag,
    }


def _load_labels(task: SampleTask, labelset: str, grid: GridSpec) -> Tuple[Optional[np.ndarray], Dict[str, np.ndarray]]:
    """The keyframe's (X, Y, Z) uint8 labels (255 ignore), or None for an unlabelled frame, and its
    visibility masks ({} unless the labels are Occ3D's)."""
    if not task.label_path:
        if labelset != "semantickitti":
            raise DataError(None, "no label file for this keyframe", task.token)
        return None, {}
    try:
        if labelset == "semantickitti":
            return load_ssc_labels(task.label_path, task.invalid_path or None, grid.shape), {}
        if labelset == "occ3d":
            frame = read_occ3d_labels(task.label_path, task.token)
            return from_challenge(frame.semantics), {"mask_lidar": frame.mask_lidar, "mask_camera": frame.mask_camera}
        return load_occupancy(task.label_path, grid), {}
    except DataError as exc:
        raise DataError(exc.path, exc.reason, task.token) from None


def points_in_frame(points: np.ndarray, transform: np.ndarray, grid: GridSpec) -> np.ndarray:
    """(N, C) points (x, y, z first) moved by the (4, 4) ``transform``, keeping those inside ``grid``'s range;
    the other columns ride along."""
    out = np.array(points, dtype=np.float32, copy=True)
    out[:, :3] = points[:, :3].astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
    return out[grid.contains_points(out)]  # judged as stored: float32 may round 39.99999 up to 40


def _safe_process(task: SampleTask, cfg: PrepConfig):
    try:
        return process_sample(task, cfg), None
    except DataError as exc:
        return None, Skipped(task.token, exc.path or "", str(exc))


@dataclass
class ShardOutcome:
    index: int
    samples: int
    skipped: List[Skipped]
    failed: Optional[str] = None  # with --on-error stop: the first error; the shard was not written


def build_shard(
    out: Path,
    index: int,
    tasks: Sequence[SampleTask],
    cfg: PrepConfig,
    on_error: str,
    tick: Callable[[], None] = lambda: None,
) -> ShardOutcome:
    """Process a shard's samples in order and write the shard (atomically, with its sidecar). With
    ``on_error="stop"`` the first bad sample ends the shard unwritten; with ``"skip"`` it is recorded."""
    rows, skipped = [], []
    for task in tasks:
        row, skip = _safe_process(task, cfg)
        tick()
        if skip is not None:
            if on_error == "stop":
                return ShardOutcome(index, 0, [], failed=skip.reason)
            skipped.append(skip)
        else:
            rows.append(row)
    if rows:
        write_shard(out, index, rows, skipped, cfg.row_group_size)
    else:
        write_empty_shard(out, index, skipped)
    return ShardOutcome(index, len(rows), skipped)


_progress = None  # in a pool worker: the queue its finished samples are counted on (set by _init_worker)


def _shard_worker(args) -> ShardOutcome:
    out, index, tasks, cfg, on_error = args
    return build_shard(Path(out), index, tasks, cfg, on_error, lambda: _progress.put(1))


def _init_worker(progress) -> None:
    global _progress
    _progress = progress
    # numpy's BLAS pool and open3d's fight on small machines (measured); the workers already use the
    # cores, and OpenCV's own pool on 256-pixel images only adds hand-offs (the resize ran about 20%
    # faster with one OpenCV thread, measured in one process on 2 cores)
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import cv2

    cv2.setNumThreads(1)
    reuse_freed_memory()


# --- planning --------------------------------------------------------------------------------------
def library_versions() -> Dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for dist in (
        "tacocc",
        "numpy",
        "pyarrow",
        "nuscenes-devkit",
        "opencv-python-headless",
        "open3d-cpu",
        "open3d",
        "scipy",
        "numba",
    ):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    return out


def make_plan(tasks: Sequence[SampleTask], cfg: PrepConfig, source: dict) -> dict:
    tokens = [t.token for t in tasks]
    shards = [tokens[i : i + cfg.samples_per_shard] for i in range(0, len(tokens), cfg.samples_per_shard)]
    return {
        "config": cfg.to_dict(),
        "versions": library_versions(),
        "source": source,
        "shards": shards,
        "token_split": {t.token: t.split for t in tasks},
    }


@dataclass
class PrepResult:
    written: int  # shards written by this run
    reused: int  # shards found finished and verified
    samples: int
    skipped: List[Skipped]
    manifest: Optional[dict]
    seconds: float


class PrepFailed(Exception):
    """A sample failed with --on-error stop; finished shards are kept."""


def _collect(pending, count: int, queue, bar) -> List[ShardOutcome]:
    """Outcomes of the pool's shards in order, advancing ``bar`` per sample meanwhile; stops early at a
    failed shard (under --on-error stop the pool is then torn down; finished shards stay finished)."""
    import queue as queue_mod

    outcomes: List[ShardOutcome] = []
    it = iter(pending)
    while len(outcomes) < count:
        try:
            outcome = it.next(timeout=0.2)
        except mp.TimeoutError:
            outcome = None
        while True:
            try:
                queue.get_nowait()
                bar.update(1)
            except queue_mod.Empty:
                break
        if outcome is not None:
            outcomes.append(outcome)
            if outcome.failed:
                break
    if not any(o.failed for o in outcomes):  # the last counts may still be on their way
        done = sum(o.samples + len(o.skipped) for o in outcomes)
        bar.update(max(0, done - bar.n))
    return outcomes


def run_prep(
    tasks: Sequence[SampleTask],
    cfg: PrepConfig,
    out: Path,
    source: dict,
    workers: int = 1,
    num_shards: int = 1,
    shard_index: int = 0,
    on_error: str = "stop",
    show_progress: bool = True,
) -> PrepResult:
    """Build (or finish) the cache at ``out`` from ``tasks``; see the module docstring. The processes
    that build shards (this one with ``workers <= 1``) keep freed memory for reuse
    (``pipelines/malloc.py``); the bytes written do not depend on it."""
    from tqdm import tqdm

    if not 0 <= shard_index < num_shards:
        raise ValueError(f"--shard-index must be in 0..{num_shards - 1}, got {shard_index}")
    if on_error not in ("stop", "skip"):
        raise ValueError(f"--on-error must be stop or skip, got {on_error!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plan = make_plan(tasks, cfg, source)
    write_plan(out, plan)
    by_token = {t.token: t for t in tasks}
    mine = [i for i in range(len(plan["shards"])) if i % num_shards == shard_index]
    todo, reused = [], 0
    for i in mine:
        if finished_shard(out, i) is not None:
            reused += 1
        else:
            todo.append(i)
    total = sum(len(plan["shards"][i]) for i in todo)
    t0 = time.perf_counter()
    bar = tqdm(total=total, unit="sample", desc="prep", disable=not show_progress, dynamic_ncols=True)
    jobs = [(i, [by_token[tok] for tok in plan["shards"][i]]) for i in todo]
    outcomes: List[ShardOutcome] = []
    try:
        if workers <= 1:
            reuse_freed_memory()  # process-wide, as in the pool's workers (pipelines/malloc.py)
            for i, shard_tasks in jobs:
                outcomes.append(build_shard(out, i, shard_tasks, cfg, on_error, lambda: bar.update(1)))
                if outcomes[-1].failed:
                    break
        else:
            # Each worker builds and writes whole shards: rows (megabytes of points each) never cross
            # processes, and the main process only counts progress. Shard bytes do not depend on who wrote them.
            # The progress queue reaches the workers when they start (a Manager's proxy could travel with
            # each task instead, but starting the Manager's process cost half a second per run).
            ctx = mp.get_context("spawn")
            queue = ctx.Queue()
            with ctx.Pool(workers, initializer=_init_worker, initargs=(queue,)) as pool:
                pending = pool.imap(_shard_worker, [(str(out), i, t, cfg, on_error) for i, t in jobs])
                outcomes = _collect(pending, len(jobs), queue, bar)
    finally:
        bar.close()
    failed = next((o.failed for o in outcomes if o.failed), None)
    if failed is not None:
        raise PrepFailed(failed)
    written = len(outcomes)
    samples = sum(o.samples for o in outcomes)
    skipped_all = [s for o in outcomes for s in o.skipped]
    manifest = merge_manifest(out, written={o.index for o in outcomes})
    return PrepResult(written, reused, samples, skipped_all, manifest, time.perf_counter() - t0)
