"""The voxel walks: hand-counted rays, the compiled loops against their numpy twins."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc.grid import GridSpec, nuscenes_occ_grid
from tacocc_prep.labels.raycast import first_hit_cells, segment_cells
from tacocc_prep.labels.visibility import cameras_visible

GRID = nuscenes_occ_grid()
PATHS = [False, True]  # numba is in the prep extra: the compiled loops run even with TACOCC_NUMBA=0 when asked


@pytest.mark.parametrize("compiled", PATHS)
def test_a_ray_along_x_crosses_the_cells_of_its_row(compiled):
    o = np.array([0.1, 0.2, 0.3])  # voxel (100, 100, 10)
    seen = segment_cells(o, np.array([[10.1, 0.2, 0.3]]), GRID, compiled=compiled)
    assert seen.sum() == 21 and seen[100:121, 100, 10].all()  # 0.1 .. 10.1 m: voxels 100..120
    occupied = np.zeros(GRID.shape, bool)
    occupied[110, 100, 10] = True
    hit = first_hit_cells(o, np.array([[1.0, 0, 0]]), occupied, GRID, compiled=compiled)
    assert hit.sum() == 11 and hit[100:111, 100, 10].all()  # up to and including the occupied voxel
    free = first_hit_cells(o, np.array([[-1.0, 0, 0]]), occupied, GRID, compiled=compiled)
    assert free.sum() == 101 and free[:101, 100, 10].all()  # to the grid's edge


@pytest.mark.parametrize("compiled", PATHS)
def test_a_ray_from_outside_starts_where_it_enters(compiled):
    o = np.array([-60.0, 0.25, 0.25])
    hit = first_hit_cells(o, np.array([[1.0, 0, 0]]), np.zeros(GRID.shape, bool), GRID, compiled=compiled)
    assert hit.sum() == 200 and hit[:, 100, 10].all()
    assert segment_cells(o, np.array([[-55.0, 0.25, 0.25]]), GRID, compiled=compiled).sum() == 0  # never inside


def test_compiled_and_numpy_walks_mark_the_same_cells():
    rng = np.random.default_rng(0)
    for origin in (np.array([0.3, -0.2, 0.1]), np.array([0.0, -80.0, 0.0])):
        ends = rng.uniform([-70, -70, -6], [70, 70, 6], (20000, 3))
        a = segment_cells(origin, ends, GRID, compiled=True)
        b = segment_cells(origin, ends, GRID, compiled=False)
        assert a.sum() > 10000 and np.array_equal(a, b)
        occ = rng.random(GRID.shape) < 0.003
        d = rng.normal(size=(30000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        a = first_hit_cells(origin, d, occ, GRID, compiled=True)
        b = first_hit_cells(origin, d, occ, GRID, compiled=False)
        assert a.sum() > 1000 and np.array_equal(a, b)


def test_a_camera_sees_a_wall_and_not_behind_it():
    grid = GridSpec((-10, -10, -2, 10, 10, 2), (0.5, 0.5, 0.5))
    occupied = np.zeros(grid.shape, bool)
    occupied[30, 16:24, :] = True  # a wall at x 5..5.5 m, y -2..2 m
    occupied[35, :, :] = True  # another at x 7.5..8 m, across the grid
    K = np.array([[100.0, 0, 100], [0, 100, 50], [0, 0, 1]])
    cam_to_global = np.array(
        [[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1.0]]
    )  # at the origin, looking along +x
    seen = cameras_visible([(cam_to_global, K, 200, 100)], np.eye(4), occupied, grid)
    assert seen[30, 16:24].all()  # the near wall's face
    assert seen[20:30, 20, 4].all()  # the free voxels in front of it, along the optical axis
    assert not seen[31:35, 18:22].any()  # nothing behind it ...
    # ... the far wall where it shows past the near one (|y| from 2.95 m to the 45 degree edge at 7.75 m), not behind it
    assert seen[35, 5:14].all(axis=0).any() and seen[35, 26:35].any() and not seen[35, 17:23].any()
    assert not seen[:20].any()  # nothing behind the camera
