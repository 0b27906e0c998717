"""GridSpec: shapes, world <-> index, range masks at their boundaries (counted by hand)."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc.grid import GridSpec, nuscenes_occ_grid, semantickitti_grid


def test_presets_have_the_published_shapes():
    assert nuscenes_occ_grid().shape == (200, 200, 16)
    assert semantickitti_grid().shape == (256, 256, 32)


def test_world_index_round_trip_and_half_open_cells():
    g = nuscenes_occ_grid()
    assert g.world_to_index(np.array([[-50.0, -50.0, -5.0]])).tolist() == [[0, 0, 0]]
    assert g.world_to_index(np.array([[-49.51, 0.0, 2.99]])).tolist() == [[0, 100, 15]]
    assert g.contains_points(np.array([[50.0, 0, 0], [49.999, 0, 0]])).tolist() == [False, True]
    idx = np.array([[3, 7, 2]])
    assert np.allclose(g.index_to_world(idx), [[-48.25, -46.25, -3.75]])
    assert g.world_to_index(g.index_to_world(idx)).tolist() == idx.tolist()


def test_square_range_mask_counted_by_hand():
    g = nuscenes_occ_grid()
    # 25 m: centres with |x|, |y| <= 12.5 -> 12.25 is in, 12.75 out: 25 columns each side of 0 -> 50 x 50
    m = g.range_mask(25.0)
    assert m[:, :, 0].sum() == 50 * 50 and m.all(axis=2).sum() == 2500
    assert g.range_mask(100.0).all()


def test_radial_mask_is_inside_the_square_one():
    g = nuscenes_occ_grid()
    sq, rad = g.range_mask(50.0, "square"), g.range_mask(50.0, "radial")
    assert np.all(sq | ~rad) and rad.sum() < sq.sum()


def test_boundary_centres_on_a_fine_grid_are_inside():
    g = GridSpec((-5.2, -5.2, 0.0, 5.2, 5.2, 0.2), (0.2, 0.2, 0.2))
    # a 10.2 m window: centres at +-5.1 are on the boundary, hence inside: all but the outermost ring
    m = g.range_mask(10.2)[:, :, 0]
    assert m.sum() == 52 * 52 and not g.range_mask(10.0)[:, :, 0][0].any()


def test_bad_grids_and_modes():
    with pytest.raises(ValueError, match="whole number"):
        GridSpec((0, 0, 0, 1, 1, 1), (0.3, 0.3, 0.3))
    with pytest.raises(ValueError, match="square' or 'radial'"):
        nuscenes_occ_grid().range_mask(25, "diamond")
