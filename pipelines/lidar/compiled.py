"""The numba switch of lidar prep, and the loops more than one stage shares.

Every lidar stage (``aggregate``, ``screen``, ``denoise``, ``voxelize``), the sky evidence and the label
ray caster run a numba loop where numba imports, beside a numpy twin that returns exactly the same
values: a stable sort has one answer; the loops use the same float64 arithmetic in the same order;
the outlier search's decisions are exact whatever the sort order and the angles' last bits (their
bounds carry slack). The numpy code works in whole-array steps, which leaves costs it cannot avoid:
a comparison sort (``np.sort`` of 300,000 keys: 12-17 ms, twice per keyframe), a temporary array per
arithmetic step, libm's scalar ``arctan2`` (12 ms per 300,000 float32 angles) and, in the outlier
search, arrays of every candidate pair where a loop could stop at the ``k``-th neighbour.
``benchmarks/bench_lidar.py`` measures both.

numba is a dependency of the ``prep`` extra. Where it does not import (a Python it has no wheel for),
or with ``TACOCC_NUMBA=0`` in the environment (read at import; spawned prep workers inherit it),
``AVAILABLE`` is False and the callers take the numpy path: the same results, slower. The stages read
``AVAILABLE`` from this module when they run, so it is the one switch for all of them.
Compiled code is cached beside each file that defines a loop (``cache=True``; numba falls back to a
per-user cache directory where that is read-only): the first run compiles for about 10 s, later
processes load the cache, which with numba's import costs about 1 s per process (a prep worker pays it
once). numba keys a cache entry by the file that defines the loop, so after editing ``fast_atan2`` here
clear the caches of the files whose loops call it (``denoise.py``, ``sky_kernels.py``).

- ``sorted_order``: the stable argsort of non-negative int64 keys that denoise and voxelize share
  (``radix_sorted_order`` compiled, a packed ``np.sort`` in numpy);
- ``fast_atan2``: atan2 to within 2e-7 rad, for the loops that bin directions.
"""

from __future__ import annotations

import math
import os
from typing import Optional, Tuple

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is in the prep extra; this keeps the numpy path usable
    numba = None

AVAILABLE = numba is not None and os.environ.get("TACOCC_NUMBA", "1") != "0"

_MAX_DIGIT_BITS = 12  # radix digits of at most 4096 buckets: their counts fit in L1


def _jit(fn):
    if numba is None:
        return fn
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # "no locator available": neither this folder nor a user cache is writable
        return numba.njit(cache=False, nogil=True)(fn)  # compiled in every process instead


@_jit
def _radix_order(keys: np.ndarray, max_digit_bits: int) -> Tuple[np.ndarray, np.ndarray]:
    n = keys.shape[0]
    if n < 2:
        return np.arange(n), keys.copy()
    index_bits = 1
    while (1 << index_bits) < n:
        index_bits += 1
    top = keys.max()
    key_bits = 1
    while key_bits < 63 and (top >> key_bits) > 0:
        key_bits += 1
    # Keys too wide to carry their row index in the low bits carry it in a second array.
    packed = index_bits + key_bits <= 63
    passes = (key_bits + max_digit_bits - 1) // max_digit_bits
    digit = (key_bits + passes - 1) // passes  # equal digits: 27 bits in 3 passes of 9, not 12 + 12 + 3
    buckets = 1 << digit
    mask = buckets - 1
    count = np.zeros((passes, buckets), np.int64)
    for i in range(n):  # every pass's histogram in one read
        v = keys[i]
        for d in range(passes):
            count[d, (v >> (d * digit)) & mask] += 1
    first = index_bits if packed else 0
    cur = np.empty(n, np.int64)
    order = np.arange(n)
    for i in range(n):
        cur[i] = (keys[i] << index_bits) | i if packed else keys[i]
    nxt = np.empty_like(cur)
    nxt_order = np.empty(n if not packed else 0, np.int64)
    for d in range(passes):
        shift = first + d * digit
        c = count[d]
        if c[(cur[0] >> shift) & mask] == n:  # a digit all keys share moves nothing
            continue
        total = 0
        for b in range(buckets):
            t = c[b]
            c[b] = total
            total += t
        for i in range(n):  # stable: equal digits keep their order
            v = cur[i]
            b = (v >> shift) & mask
            j = c[b]
            c[b] = j + 1
            nxt[j] = v
            if not packed:
                nxt_order[j] = order[i]
        cur, nxt = nxt, cur
        if not packed:
            order, nxt_order = nxt_order, order
    if packed:
        low = (1 << index_bits) - 1
        for i in range(n):
            order[i] = cur[i] & low
            cur[i] >>= index_bits
    return order, cur


def radix_sorted_order(keys: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(N,) non-negative int64 keys -> (order, keys[order]) with ``order`` the stable argsort: a least
    significant digit radix sort, linear in N (``sorted_order`` holds the numpy twin)."""
    keys = np.ascontiguousarray(keys, dtype=np.int64)
    if len(keys) and keys.min() < 0:
        raise ValueError("radix_sorted_order: keys must be non-negative")
    order, cur = _radix_order(keys, _MAX_DIGIT_BITS)
    return order.astype(np.intp, copy=False), cur


def sorted_order(keys: np.ndarray, compiled: Optional[bool] = None) -> Tuple[np.ndarray, np.ndarray]:
    """(N,) non-negative int64 keys -> (order, keys[order]): a stable argsort.

    ``compiled`` (default: when numba imports) runs ``radix_sorted_order``, a radix sort
    with the same answer, about 2x faster on 300,000 keys (5.5 against 12 ms). Otherwise the row index is
    packed into the low bits of each key so that one ``np.sort`` (several times faster than ``argsort``,
    and stable by construction since packed keys are distinct) does the work; keys too wide for that
    fall back to a stable ``argsort``.
    """
    keys = np.asarray(keys, dtype=np.int64)
    if AVAILABLE if compiled is None else compiled:
        return radix_sorted_order(keys)
    n = len(keys)
    bits = max(1, (n - 1).bit_length())
    top = int(keys.max()) if n else 0
    if top.bit_length() + bits > 63:
        order = np.argsort(keys, kind="stable")
        return order, keys[order]
    packed = keys << bits
    packed |= np.arange(n, dtype=np.int64)
    packed.sort()
    return packed & ((1 << bits) - 1), packed >> bits


_TAN_PI_8 = 0.41421356237309503


@_jit
def _atan_01(t):
    """atan(t) for 0 <= t <= 1: reduced to |u| <= tan(pi / 8) and Cephes' atanf polynomial (absolute error
    below 2e-7 rad, tested against numpy's arctan2)."""
    base = 0.0
    if t > _TAN_PI_8:
        t = (t - 1.0) / (t + 1.0)
        base = math.pi / 4
    z = t * t
    poly = ((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1
    return base + (poly * z * t + t)


@_jit
def fast_atan2(y: float, x: float) -> float:
    """atan2(y, x) in [-pi, pi] to within 2e-7 rad, several times faster than libm's."""
    ax, ay = abs(x), abs(y)
    if ax == 0.0 and ay == 0.0:
        return 0.0
    if ay <= ax:
        a = _atan_01(ay / ax)
    else:
        a = math.pi / 2 - _atan_01(ax / ay)
    if x < 0.0:
        a = math.pi - a
    return -a if y < 0.0 else a
