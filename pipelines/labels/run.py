"""Running `tacocc-prep labels` over many scenes: jobs, worker processes, resume and the manifest.

Work is split by scene (a scene's labels need all of its lidar): scene ``i`` of the chosen scenes, in
split order, belongs to job ``i % num_shards``. A job runs its scenes in ``workers`` processes. Every
label file is written atomically, and once all of a scene's files exist a record of them (their
sha256 and the config that made them) goes to ``<out>/.tacocc-labels/<scene>.json``, also atomically;
a rerun of the same command skips the scenes whose record matches the config and whose files still
match their checksums, and redoes the others, so a run killed at any moment resumes and ends with the
same bytes (the pipeline is deterministic: open3d's Poisson runs on one thread). Whichever job finds
every scene recorded writes ``<out>/labels_manifest.json``: the config, the library versions, per
scene the keyframes written and the samples skipped with their reasons.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import platform
import queue as queue_module
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from tacocc.io import write_text_atomic

from .config import LabelConfig
from .scene import SceneResult, label_scene
from .scene_reader import SceneTask

RECORDS_DIR = ".tacocc-labels"
MANIFEST = "labels_manifest.json"
FORMAT = 1


@dataclass
class LabelsRun:
    scenes_done: int = 0  # scenes labelled by this run
    scenes_reused: int = 0  # scenes already finished by an earlier run
    keyframes: int = 0  # label files written by this run
    skipped: List[Tuple[str, str, str]] = field(default_factory=list)  # (scene, token, reason)
    seconds: float = 0.0
    stage_seconds: Dict[str, float] = field(default_factory=lambda: defaultdict(float))  # summed over workers
    manifest: Optional[dict] = None


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def record_path(out: Path, scene: str) -> Path:
    return Path(out) / RECORDS_DIR / f"{scene}.json"


def finished(out: Path, task: SceneTask, cfg: LabelConfig) -> Optional[dict]:
    """The scene's record when it is complete for this config (every file present with its checksum)."""
    path = record_path(out, task.name)
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if rec.get("format") != FORMAT or rec.get("config") != cfg.to_dict():
        return None
    for name, digest in rec.get("files", {}).items():
        f = Path(out) / "samples" / name
        if not f.is_file() or _sha256(f) != digest:
            return None
    return rec


def _write_record(out: Path, task: SceneTask, cfg: LabelConfig, result: SceneResult) -> dict:
    rec = {
        "format": FORMAT,
        "scene": task.name,
        "split": task.split,
        "config": cfg.to_dict(),
        "keyframes": len(task.keyframes),
        "files": {Path(p).name: _sha256(Path(p)) for p in sorted(result.written)},
        "skipped": [{"token": t, "reason": r} for t, r in result.skipped],
    }
    write_text_atomic(record_path(out, task.name), json.dumps(rec, indent=1, sort_keys=True) + "\n")
    return rec


def _versions() -> Dict[str, str]:
    import numpy
    import scipy
    import trimesh

    from ..open3d_import import import_open3d

    out = {
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "trimesh": trimesh.__version__,
        "open3d": import_open3d().__version__,
    }
    try:
        from importlib.metadata import version

        out["nuscenes-devkit"] = version("nuscenes-devkit")
    except Exception:  # pragma: no cover - metadata missing in an odd install
        pass
    return out


def write_manifest(out: Path, tasks: Sequence[SceneTask], cfg: LabelConfig, source: dict) -> Optional[dict]:
    """``labels_manifest.json`` once every scene of ``tasks`` has its record; None before that."""
    scenes = {}
    for task in tasks:
        rec = finished(out, task, cfg)
        if rec is None:
            return None
        scenes[task.name] = {
            "split": rec["split"],
            "keyframes": rec["keyframes"],
            "labels": sum(1 for n in rec["files"] if n.endswith(".npy")),
            "skipped": rec["skipped"],
        }
    manifest = {
        "format": FORMAT,
        "config": cfg.to_dict(),
        "source": source,
        "versions": _versions(),
        "counts": {
            "scenes": len(scenes),
            "labels": sum(s["labels"] for s in scenes.values()),
            "skipped": sum(len(s["skipped"]) for s in scenes.values()),
        },
        "scenes": scenes,
    }
    write_text_atomic(Path(out) / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return manifest


_TICKS = None  # a worker's progress queue, handed over at the pool's start (a Queue cannot be pickled per task)


def _init_worker(ticks) -> None:
    global _TICKS
    _TICKS = ticks
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _run_one(args) -> Tuple[str, SceneResult, Optional[dict]]:
    task, cfg, out, on_error = args
    ticks = _TICKS
    result = label_scene(
        task, cfg, threads=1, on_error=on_error, progress=(lambda: ticks.put(1)) if ticks is not None else None
    )
    return task.name, result, _write_record(Path(out), task, cfg, result)


def run_labels(
    tasks: Sequence[SceneTask],
    cfg: LabelConfig,
    out: Path,
    source: dict,
    workers: int = 1,
    num_shards: int = 1,
    shard_index: int = 0,
    on_error: str = "stop",
    show_progress: bool = True,
    threads: int = 0,
) -> LabelsRun:
    """Label this job's scenes of ``tasks`` (see the module docstring). ``threads``: for one worker, the
    threads of its KD-trees (0: the machine's cores). A DataError in a scene stops the run (unless
    ``on_error="skip"``); the scenes finished before it keep their records."""
    from tqdm import tqdm

    out = Path(out)
    t0 = time.perf_counter()
    run = LabelsRun()
    mine = [t for i, t in enumerate(tasks) if i % num_shards == shard_index]
    todo = []
    for task in mine:
        if finished(out, task, cfg) is not None:
            run.scenes_reused += 1
        else:
            todo.append(task)
    total = sum(len(t.keyframes) for t in todo)
    bar = tqdm(total=total, unit="keyframe", desc="labels", disable=not show_progress, dynamic_ncols=True)

    def collect(name: str, result: SceneResult) -> None:
        run.scenes_done += 1
        run.keyframes += sum(1 for p in result.written if p.endswith(".npy"))
        run.skipped += [(name, t, r) for t, r in result.skipped]
        for k, v in result.seconds.items():
            run.stage_seconds[k] += v

    try:
        if workers <= 1 or len(todo) <= 1:
            for task in todo:
                result = label_scene(
                    task,
                    cfg,
                    threads=threads or (os.cpu_count() or 1),
                    on_error=on_error,
                    progress=lambda: bar.update(1),
                )
                _write_record(out, task, cfg, result)
                collect(task.name, result)
        else:
            ctx = mp.get_context("spawn")
            ticks = ctx.Queue()
            with ctx.Pool(min(workers, len(todo)), initializer=_init_worker, initargs=(ticks,)) as pool:
                pending = pool.imap_unordered(_run_one, [(t, cfg, str(out), on_error) for t in todo])
                done = 0
                while done < len(todo):
                    try:
                        while True:
                            ticks.get_nowait()
                            bar.update(1)
                    except queue_module.Empty:
                        pass
                    try:
                        name, result, _ = pending.next(timeout=0.5)
                    except mp.TimeoutError:
                        continue
                    collect(name, result)
                    done += 1
        bar.update(bar.total - bar.n)  # the last ticks may trail the last result
    finally:
        bar.close()
    run.manifest = write_manifest(out, tasks, cfg, source)
    run.seconds = time.perf_counter() - t0
    return run
