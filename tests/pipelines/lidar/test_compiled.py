"""tacocc_prep.lidar.compiled: the numba switch, the radix sort and fast_atan2 against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc_prep.lidar import compiled as numba_switch
from tacocc_prep.lidar.compiled import sorted_order
from tacocc_prep.lidar.denoise import _spherical_keys


def test_numba_imports():
    assert numba_switch.AVAILABLE  # a dependency of the prep extra: without it these tests fail, not skip


def test_kernels_compile_without_a_writable_cache(monkeypatch):
    # numba raises at decoration when no cache folder is writable (a read-only install, no home): the
    # kernels then compile without caching instead of breaking the import
    import numba

    real = numba.njit

    def njit(*args, **kwargs):
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function 'f': no locator available for file 'x.py'")
        return real(*args, **kwargs)

    monkeypatch.setattr(numba, "njit", njit)

    def double(a):
        return a * 2

    assert numba_switch._jit(double)(21) == 42


@pytest.mark.parametrize(
    "n, top", [(1000, 50), (1000, 2**36), (300_000, 2**36), (1000, 2**53), (1000, 2**62), (2, 1), (1, 7), (0, 1)]
)
def test_radix_sort_is_the_stable_argsort(n, top):
    # 2**53 and 2**62 with 1000 rows leave no room for the row index in the key: the two-array path
    rng = np.random.default_rng(n + top)
    keys = rng.integers(0, top, n)
    order, sorted_keys = numba_switch.radix_sorted_order(keys)
    np.testing.assert_array_equal(order, np.argsort(keys, kind="stable"))
    np.testing.assert_array_equal(sorted_keys, np.sort(keys))


def test_radix_sort_keeps_ties_in_input_order_and_skips_shared_digits():
    keys = np.array([5, 3, 5, 5, 0, 3, 1 << 40, 5])  # every low digit of 1 << 40 is shared with 0
    order, sorted_keys = numba_switch.radix_sorted_order(keys)
    np.testing.assert_array_equal(order, [4, 1, 5, 0, 2, 3, 7, 6])
    np.testing.assert_array_equal(sorted_keys, [0, 3, 3, 5, 5, 5, 5, 1 << 40])
    same = np.full(10, 9)
    np.testing.assert_array_equal(numba_switch.radix_sorted_order(same)[0], np.arange(10))
    with pytest.raises(ValueError, match="non-negative"):
        numba_switch.radix_sorted_order(np.array([1, -1]))


def test_sorted_order_gives_the_same_answer_either_way():
    keys = np.random.default_rng(2).integers(0, 2**30, 5000)
    for a, b in zip(sorted_order(keys, compiled=True), sorted_order(keys, compiled=False)):
        np.testing.assert_array_equal(a, b)


def test_fast_atan2_is_within_2e7_rad_of_numpy_everywhere():
    # every octant and its borders, the axes, both zeros, tiny and huge magnitudes
    angle = np.linspace(-np.pi, np.pi, 200_001)
    radius = np.geomspace(1e-6, 1e4, 7)
    y = (np.sin(angle)[:, None] * radius).ravel()
    x = (np.cos(angle)[:, None] * radius).ravel()
    specials = np.array(
        [
            (0.0, 1.0),
            (0.0, -1.0),
            (1.0, 0.0),
            (-1.0, 0.0),
            (1.0, 1.0),
            (-1.0, -1.0),
            (1.0, -1.0),
            (-1.0, 1.0),
            (1e-30, -1.0),
            (-1e-30, -1.0),
            (0.0, 0.0),
            (2.0, 3.0),
        ]
    )
    y, x = np.r_[y, specials[:, 0]], np.r_[x, specials[:, 1]]
    got = np.array([numba_switch.fast_atan2(a, b) for a, b in zip(y[::97], x[::97])])
    want = np.arctan2(y[::97], x[::97])
    assert np.abs(got - want).max() < 2e-7
    got_all = _spherical_keys(x, y, np.zeros_like(x), np.hypot(x, y), 0.02, np.log(0.5), 0.5, 159, 20)[2]
    err = np.abs(got_all - np.arctan2(y, x))
    assert err.max() < 2e-7, f"worst at ({y[err.argmax()]}, {x[err.argmax()]})"
    assert got_all.min() >= -np.pi and got_all.max() <= np.pi


@pytest.mark.usefixtures("kernels")
def test_sorted_order_is_a_stable_argsort():
    rng = np.random.default_rng(1)
    for keys in (
        rng.integers(0, 50, 1000),
        rng.integers(0, 2**40, 1000),
        rng.integers(0, 2**62, 1000),
        np.zeros(0, np.int64),
        np.array([7]),
    ):
        order, sorted_keys = sorted_order(keys)
        np.testing.assert_array_equal(order, np.argsort(keys, kind="stable"))
        np.testing.assert_array_equal(sorted_keys, np.sort(keys))
