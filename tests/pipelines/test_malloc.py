"""tacocc_prep.malloc: freed megabyte-sized blocks are reused instead of faulting in fresh pages."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

# Counts the page faults of allocating and freeing 2.8 MB arrays (one float64 column of an aggregated
# cloud) 40 times, after a warm-up round; PREFIX sets the allocator up, or not.
_PROBE = """
import resource
import numpy as np
{prefix}
def churn():
    for _ in range(20):
        a = np.ones(350_000)
        b = a * 2.0
        del a, b
churn()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
churn()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(prefix: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE.format(prefix=prefix)], capture_output=True, text=True, check=True
    )
    return int(out.stdout.strip())


GLIBC = platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's; elsewhere reuse_freed_memory does nothing")
def test_freed_blocks_are_reused_without_page_faults():
    tuned = _faults("from tacocc_prep.malloc import reuse_freed_memory\nassert reuse_freed_memory()")
    default = _faults("")
    # glibc's defaults mmap each array afresh: 40 arrays x ~680 pages; reused heap blocks fault none
    assert default > 10_000
    assert tuned < 100


def test_it_is_idempotent_and_answers_whether_it_applied():
    from tacocc_prep.malloc import reuse_freed_memory

    first, second = reuse_freed_memory(), reuse_freed_memory()
    assert first == second
    assert first == GLIBC
