"""Range windows on the nuScenes grid at their boundaries, counted independently of GridSpec."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tacocc.grid import nuscenes_occ_grid
from tacocc_eval.ranges import check_ranges, cumulative, range_label, range_rings

GRID = nuscenes_occ_grid()


def _centre(i: int) -> float:
    return -50.0 + 0.5 * i + 0.25  # voxel i along x or y covers [-50 + 0.5 i, -50 + 0.5 (i + 1))


def test_square_25m_is_50_by_50_columns_with_exact_boundary():
    rings = range_rings(GRID, [25.0], "square").rings.reshape(GRID.shape)
    inside = rings[:, :, 0] == 0
    assert inside.sum() == 50 * 50 and (rings == 0).sum() == 50 * 50 * 16
    # voxel 124 has its centre at 12.25 m (in), 125 at 12.75 m (out); -12.25 m is 75, -12.75 m is 74
    assert inside[124, 100] and not inside[125, 100] and inside[75, 100] and not inside[74, 100]
    assert inside[100, 124] and not inside[100, 125]
    assert inside[124, 124]  # the square's corner


def test_centre_on_the_boundary_is_inside():
    inside = range_rings(GRID, [25.5], "square").rings.reshape(GRID.shape)[:, :, 0] == 0
    assert _centre(125) == 12.75 and inside[125, 100] and not inside[126, 100]
    assert inside.sum() == 52 * 52  # indices 74..125


def test_radial_25m_against_a_plain_count():
    inside = range_rings(GRID, [25.0], "radial").rings.reshape(GRID.shape)[:, :, 0] == 0
    expected = {(i, j) for i in range(200) for j in range(200) if math.hypot(_centre(i), _centre(j)) <= 12.5}
    assert set(zip(*np.nonzero(inside))) == expected
    assert inside[124, 100] and not inside[124, 124]  # (12.25, 12.25) m is 17.3 m away: only in the square


def test_nested_rings_and_100m_square_is_the_whole_grid():
    r = range_rings(GRID, [100, 25, 50], "square")
    assert r.ranges == (25.0, 50.0, 100.0) and r.labels == ("25m", "50m", "100m", "all")
    counts = np.bincount(r.rings, minlength=4)
    assert counts.tolist() == [50 * 50 * 16, (100 * 100 - 50 * 50) * 16, (200 * 200 - 100 * 100) * 16, 0]
    radial = np.bincount(range_rings(GRID, [100], "radial").rings, minlength=2)
    assert 0 < radial[1] < 200 * 200 * 16 * 0.25  # only the corners outside the inscribed circle


def test_cumulative_sums_rings():
    ring_cm = np.arange(3 * 2 * 2).reshape(3, 2, 2)
    out = cumulative(ring_cm)
    np.testing.assert_array_equal(out[0], ring_cm[0])
    np.testing.assert_array_equal(out[2], ring_cm.sum(axis=0))


def test_bad_ranges():
    with pytest.raises(ValueError, match="positive"):
        check_ranges([25, -1], "square")
    with pytest.raises(ValueError, match="unique"):
        check_ranges([25, 25.0], "square")
    with pytest.raises(ValueError, match="mode"):
        check_ranges([25], "circle")
    assert range_label(12.5) == "12.5m" and range_label(100) == "100m"
