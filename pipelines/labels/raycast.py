"""Walking rays through a voxel grid: compiled loops (numba) beside their numpy twins.

Two walks, both Amanatides and Woo's voxel traversal (from the cell a ray enters the grid in, step to
the neighbour across whichever cell face the ray meets first):

- `segment_cells`: the cells that the segments from one origin to each end point pass through or end
  in (a lidar file's rays to its returns); its numpy twin is `tacocc_prep.synth.visibility.
  observed_voxels`, which finds the same cells by enumerating every plane crossing;
- `first_hit_cells`: the cells that rays from one origin cross up to and including their first occupied
  cell (a camera's pixels against the labels); its numpy twin `first_hit_cells_numpy` moves every live
  ray one cell per step.

The twins mark the same cells except where a ray passes exactly through a cell edge or corner (a
measure-zero set: the tests compare them on random rays). The loops are numba-compiled when numba
imports and ``TACOCC_NUMBA`` is not ``0`` (the switch of the lidar stages, `tacocc_prep.lidar.compiled`).
"""

from __future__ import annotations

import numpy as np

from tacocc.grid import GridSpec

from ..lidar.compiled import AVAILABLE, _jit


@_jit
def _walk(o, u, t0, t1, lo, size, shape, seen, occupied, stop_at_occupied):
    """Mark the cells of the ray o + t u for t in [t0, t1] (inside the grid); returns nothing."""
    cell = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    t_max = np.empty(3)
    delta = np.empty(3)
    for a in range(3):
        g = (o[a] + u[a] * t0 - lo[a]) / size[a]
        if u[a] > 0 or u[a] == 0:
            c = int(np.floor(g))
        else:
            c = int(np.ceil(g)) - 1
        cell[a] = min(max(c, 0), shape[a] - 1)
        if u[a] > 0:
            step[a] = 1
            t_max[a] = (lo[a] + (cell[a] + 1) * size[a] - o[a]) / u[a]
            delta[a] = size[a] / u[a]
        elif u[a] < 0:
            step[a] = -1
            t_max[a] = (lo[a] + cell[a] * size[a] - o[a]) / u[a]
            delta[a] = -size[a] / u[a]
        else:
            step[a] = 0
            t_max[a] = np.inf
            delta[a] = np.inf
    s1, s2 = shape[1] * shape[2], shape[2]
    while True:
        lin = cell[0] * s1 + cell[1] * s2 + cell[2]
        seen[lin] = True
        if stop_at_occupied and occupied[lin]:
            return
        a = 0
        if t_max[1] < t_max[a]:
            a = 1
        if t_max[2] < t_max[a]:
            a = 2
        if t_max[a] > t1:
            return
        cell[a] += step[a]
        if cell[a] < 0 or cell[a] >= shape[a]:
            return
        t_max[a] += delta[a]


@_jit
def _clip(o, u, length, lo, hi):
    """[t0, t1] of the ray o + t u (0 <= t <= length) inside the box [lo, hi]; t1 < t0 when it misses."""
    t0, t1 = 0.0, length
    for a in range(3):
        if u[a] == 0.0:
            if o[a] < lo[a] or o[a] > hi[a]:
                return 1.0, 0.0
            continue
        ta = (lo[a] - o[a]) / u[a]
        tb = (hi[a] - o[a]) / u[a]
        if ta > tb:
            ta, tb = tb, ta
        t0 = max(t0, ta)
        t1 = min(t1, tb)
    return t0, t1


@_jit
def _segments(origin, ends, lo, hi, size, shape, seen):
    dummy = np.zeros(1, np.bool_)
    u = np.empty(3)
    for i in range(ends.shape[0]):
        length = 0.0
        for a in range(3):
            u[a] = ends[i, a] - origin[a]
            length += u[a] * u[a]
        length = np.sqrt(length)
        if length <= 1e-6:
            continue
        inside = True
        cell = np.empty(3, np.int64)
        for a in range(3):
            u[a] /= length
            cell[a] = int(np.floor((ends[i, a] - lo[a]) / size[a]))
            inside = inside and ends[i, a] >= lo[a] and ends[i, a] < hi[a] and 0 <= cell[a] < shape[a]
        if inside:  # the return's own cell
            seen[cell[0] * shape[1] * shape[2] + cell[1] * shape[2] + cell[2]] = True
        t0, t1 = _clip(origin, u, length, lo, hi)
        if t1 >= t0:
            _walk(origin, u, t0, t1, lo, size, shape, seen, dummy, False)


@_jit
def _first_hits(origin, dirs, lo, hi, size, shape, occupied, seen):
    for i in range(dirs.shape[0]):
        u = dirs[i]
        t0, t1 = _clip(origin, u, 1e9, lo, hi)
        if t1 > t0:
            _walk(origin, u, t0 + 1e-9, t1, lo, size, shape, seen, occupied, True)


def segment_cells(origin: np.ndarray, ends: np.ndarray, grid: GridSpec, compiled: bool = None) -> np.ndarray:
    """(X, Y, Z) bool: the cells the segments ``origin`` (3,) -> ``ends`` (N, 3) (grid frame) pass through
    or end in."""
    if not (AVAILABLE if compiled is None else compiled):
        from ..synth.visibility import observed_voxels

        return observed_voxels(origin, ends, grid)
    seen = np.zeros(grid.num_voxels, np.bool_)
    _segments(
        np.asarray(origin, np.float64),
        np.ascontiguousarray(ends, np.float64),
        grid.lower,
        grid.upper,
        grid.size,
        np.asarray(grid.shape, np.int64),
        seen,
    )
    return seen.reshape(grid.shape)


def first_hit_cells(
    origin: np.ndarray, directions: np.ndarray, occupied: np.ndarray, grid: GridSpec, compiled: bool = None
) -> np.ndarray:
    """(X, Y, Z) bool: the cells rays from ``origin`` (3,) along unit ``directions`` (R, 3) (grid frame)
    cross up to and including their first cell of ``occupied`` (X, Y, Z) bool, from where they enter
    the grid to where they leave it."""
    if not (AVAILABLE if compiled is None else compiled):
        return first_hit_cells_numpy(origin, directions, occupied, grid)
    seen = np.zeros(grid.num_voxels, np.bool_)
    _first_hits(
        np.asarray(origin, np.float64),
        np.ascontiguousarray(directions, np.float64),
        grid.lower,
        grid.upper,
        grid.size,
        np.asarray(grid.shape, np.int64),
        np.ascontiguousarray(occupied, np.bool_).reshape(-1),
        seen,
    )
    return seen.reshape(grid.shape)


def first_hit_cells_numpy(
    origin: np.ndarray, directions: np.ndarray, occupied: np.ndarray, grid: GridSpec
) -> np.ndarray:
    """`first_hit_cells` in numpy: every live ray advances one cell per step."""
    shape = np.asarray(grid.shape)
    lo, size = grid.lower, grid.size
    seen = np.zeros(grid.num_voxels, bool)
    occ = np.asarray(occupied, bool).reshape(-1)
    d = np.asarray(directions, np.float64)
    o = np.asarray(origin, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_a = (lo - o) / d
        t_b = (grid.upper - o) / d
    parallel = d == 0
    inside = (o >= lo) & (o <= grid.upper)
    t_near = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t_a, t_b)).max(axis=1)
    t_far = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t_a, t_b)).min(axis=1)
    t_in = np.maximum(t_near, 0.0)
    live = t_far > t_in
    d, t_in, t_out = d[live], t_in[live] + 1e-9, t_far[live]
    g = (o + d * t_in[:, None] - lo) / size
    cell = np.clip(np.where(d >= 0, np.floor(g), np.ceil(g) - 1).astype(np.int64), 0, shape - 1)
    step = np.where(d > 0, 1, np.where(d < 0, -1, 0)).astype(np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(d != 0, size / np.abs(d), np.inf)
        t_max = np.where(d > 0, (lo + (cell + 1) * size - o) / d, np.where(d < 0, (lo + cell * size - o) / d, np.inf))
    strides = np.array([shape[1] * shape[2], shape[2], 1], np.int64)
    while len(cell):
        lin = cell @ strides
        seen[lin] = True
        axis = np.argmin(t_max, axis=1)
        rows = np.arange(len(axis))
        t_next = t_max[rows, axis]
        cell[rows, axis] += step[rows, axis]
        t_max[rows, axis] += delta[rows, axis]
        go = ~occ[lin] & (t_next <= t_out) & np.all((cell >= 0) & (cell < shape), axis=1)
        cell, step, delta, t_max, t_out = cell[go], step[go], delta[go], t_max[go], t_out[go]
    return seen.reshape(grid.shape)
