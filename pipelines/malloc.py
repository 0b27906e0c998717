"""Keep freed memory for reuse: prep's numpy temporaries are megabytes each, allocated and freed
thousands of times per keyframe.

glibc serves an allocation above its mmap threshold (128 KiB at first, growing with what was freed)
with a fresh ``mmap`` and returns it to the system on ``free``; every page of the next temporary then
faults in again and is zeroed by the kernel. On our 2-core machines denoising and voxelizing one
keyframe took 7,000 to 18,000 page faults and spent 15-30% of its time in the kernel, and two workers
faulting side by side slowed each other down (``benchmarks/bench_malloc.py`` measures it). Raising the mmap and trim thresholds keeps freed blocks in the heap, where the next
temporary of the same size reuses them: the resident size stays at the run's peak instead of dropping
between keyframes, which is what a worker needs next anyway.

Only glibc has ``mallopt``; elsewhere (macOS, musl) this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

# mallopt parameters, from glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 32 << 20  # blocks below this come from the heap (prep's temporaries are 1-16 MiB); the
# largest value every glibc accepts (older ones refuse more than HEAP_MAX_SIZE / 2 on 64-bit)
TRIM_THRESHOLD = 1 << 30  # free memory at the top of the heap is kept up to this


def reuse_freed_memory() -> bool:
    """Make this process's allocator keep freed blocks for reuse. Idempotent; returns whether the
    settings took effect (False where the C library has no ``mallopt``)."""
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1 and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
