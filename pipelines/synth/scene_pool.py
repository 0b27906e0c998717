"""Generating scenes one by one or in a process pool, with one progress bar fed by every worker.

Both layouts (nuScenes, SemanticKITTI) use it: ``generate_one(cfg, index, out, threads, tick)`` writes
scene ``index`` and calls ``tick()`` after each unit of work; results come back in scene order, so the
output does not depend on the number of workers.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Tuple

GenerateOne = Callable[[Any, int, Path, int, Callable[[], None]], Any]


def _worker(args):
    generate_one, cfg, index, out, threads, queue = args
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    return generate_one(cfg, index, Path(out), threads, lambda: queue.put(1))


def run_scenes(generate_one: GenerateOne, cfg: Any, out: Path, scenes: int, workers: int, bar, ticks: int) -> List[Any]:
    """``[generate_one(cfg, i, out, threads, tick) for i in range(scenes)]``, in ``workers`` spawned
    processes (one thread each) when ``workers > 1``; ``bar`` (a tqdm) advances by ``ticks`` in all.
    ``generate_one`` must be a module-level function (it is pickled by reference)."""
    workers = min(workers, scenes)
    if workers <= 1:
        return [generate_one(cfg, i, Path(out), 0, lambda: bar.update(1)) for i in range(scenes)]
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        queue = manager.Queue()
        with ctx.Pool(workers) as pool:
            pending = pool.map_async(_worker, [(generate_one, cfg, i, str(out), 1, queue) for i in range(scenes)])
            done = 0
            while done < ticks:
                try:
                    queue.get(timeout=1.0)
                    done += 1
                    bar.update(1)
                except Exception:  # queue.Empty, or the manager going away with a failed worker
                    if pending.ready():
                        break
            return list(pending.get())


class StageTimer:
    """Seconds per named stage of one scene: ``with timer("lidar"): ...`` adds to ``timer.seconds["lidar"]``."""

    def __init__(self) -> None:
        self.seconds: Dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        self.seconds[name] += time.perf_counter() - t0


# What each layout writes at the top of --out: its folders and its config file (written last: it marks
# a finished run). Both layouts may share one --out.
LAYOUT_OUTPUTS: Dict[str, Tuple[Tuple[str, ...], str]] = {
    "nuscenes": (("nuscenes", "occupancy", "ground_truth", "occ3d"), "synth_config.json"),
    "semantickitti": (("semantickitti", "semantickitti_truth"), "semantickitti_synth.json"),
}


def prepare_output(out: Path, overwrite: bool, layout: str) -> None:
    """Refuse a directory that holds something other than synthetic datasets (unless ``overwrite``);
    clear ``layout``'s earlier output only, keeping the other layout's."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        ours = any((out / name).exists() for dirs, config in LAYOUT_OUTPUTS.values() for name in dirs + (config,))
        if not ours and not overwrite:
            raise ValueError(
                f"--out {out}: directory is not empty and holds no synthetic dataset; pass --overwrite to write into it"
            )
        dirs, config = LAYOUT_OUTPUTS[layout]
        for d in dirs:
            shutil.rmtree(out / d, ignore_errors=True)
        (out / config).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
