"""Fixtures for the evaluation tests; the data builders are in ``eval_testdata``."""

from __future__ import annotations

import pytest

from tacocc.grid import GridSpec


@pytest.fixture
def small_grid() -> GridSpec:
    """16 x 16 x 4 voxels of 0.5 m around the origin: ranges 2..8 m cut through it."""
    return GridSpec((-4.0, -4.0, -1.0, 4.0, 4.0, 1.0), (0.5, 0.5, 0.5))
