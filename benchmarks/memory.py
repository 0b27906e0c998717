"""Peak resident memory of one call, sampled every millisecond with psutil (shared by the benchmarks).

Run each measured method in a fresh process: the resident set only grows back to the OS lazily, so a
second method measured in the same process would inherit the first one's pages.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Tuple


def peak_rss_mib(fn: Callable[[], Any]) -> Tuple[float, Any]:
    """(peak RSS above the level at the call's start in MiB, fn's return value)."""
    import psutil

    proc, peak, done = psutil.Process(), [0], threading.Event()
    base = proc.memory_info().rss

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], proc.memory_info().rss - base)
            time.sleep(0.001)

    sampler = threading.Thread(target=sample)
    sampler.start()
    try:
        out = fn()
    finally:
        done.set()
        sampler.join()
    return peak[0] / 2**20, out


def time_calls(fn: Callable[[], Any], repeat: int) -> list:
    """Wall times of ``repeat`` calls."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def measure(fn: Callable[[], Any], repeat: int) -> Tuple[float, float, Any]:
    """(best wall time of ``repeat`` calls, peak MiB of one call, that call's result); warm-up first."""
    fn()
    peak, out = peak_rss_mib(fn)
    return min(time_calls(fn, repeat)), peak, out


def in_fresh_process(target: Callable[..., None], *args: Any) -> Any:
    """Run ``target(*args, queue)`` in a spawned process and return what it put on the queue, so each
    measured method starts from a clean resident set."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=target, args=(*args, q))
    p.start()
    out = q.get()
    p.join()
    return out
