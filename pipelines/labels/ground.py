"""Completing the ground where the lidar never saw it (a step SurroundOcc's recipe does not have).

A spinning lidar 1.8 m above the road sees the ground only out to where its lowest beams land and only
where nothing stands in the way: behind buildings, under parked cars and beyond about 50 m the
aggregated scene has no ground, so a label built from points alone leaves most of the grid's ground
free (measured on the synthetic world: 40 % of the ground voxels of a keyframe). This step fills it as a
height field on a bird's-eye-view grid of ``cell`` metres in the global frame:

- a cell is *observed* where labelled static points of a flat class (driveable_surface, other_flat,
  sidewalk, terrain) fall in it: its height is their median z, its class their most frequent class;
- every other cell within ``radius`` metres of an observed one takes the height and the class of the
  nearest observed cell (scipy's exact Euclidean distance transform), and gets points on a lattice of
  ``cell / 2`` (every voxel of a 2x coarser grid, however it is turned, then holds one of them).

On flat ground that is exact; on slopes it extends the nearest observed height. ``LabelConfig.ground_fill``
turns it off (SurroundOcc's labels as they are).
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

FLAT_CLASSES = (11, 12, 13, 14)  # driveable_surface, other_flat, sidewalk, terrain


def ground_heights(
    points: np.ndarray, classes: np.ndarray, lo_xy: np.ndarray, hi_xy: np.ndarray, cell: float
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The observed ground on the BEV grid over [lo_xy, hi_xy] (shape (I, J) of ``cell`` metres):
    (median height (I, J), lowest height (I, J), most frequent flat class (I, J) uint8), NaN / 0 where no
    flat point fell."""
    shape = tuple(int(n) for n in np.ceil((np.asarray(hi_xy, float) - lo_xy) / cell))
    flat = np.isin(classes, FLAT_CLASSES)
    p, c = points[flat], classes[flat].astype(np.int64)
    ij = np.floor((p[:, :2] - lo_xy) / cell).astype(np.int64)
    ok = np.all((ij >= 0) & (ij < np.asarray(shape)), axis=1)
    p, c, ij = p[ok], c[ok], ij[ok]
    median = np.full(shape[0] * shape[1], np.nan)
    lowest = median.copy()
    cls = np.zeros(shape[0] * shape[1], np.uint8)
    if len(p):
        lin = ij[:, 0] * shape[1] + ij[:, 1]
        order = np.lexsort((p[:, 2], lin))  # by cell, then height: the median is the middle row of a cell
        lin, z, c = lin[order], p[order, 2], c[order]
        starts = np.r_[0, np.flatnonzero(np.diff(lin)) + 1]
        counts = np.diff(np.r_[starts, len(lin)])
        median[lin[starts]] = z[starts + counts // 2]
        lowest[lin[starts]] = z[starts]
        votes = np.bincount(lin * 17 + c, minlength=shape[0] * shape[1] * 17).reshape(-1, 17)
        cls = votes.argmax(axis=1).astype(np.uint8)
    return median.reshape(shape), lowest.reshape(shape), cls.reshape(shape)


def ground_fill(
    median: np.ndarray, cls: np.ndarray, lo_xy: np.ndarray, cell: float, radius: float
) -> Tuple[np.ndarray, np.ndarray]:
    """(G, 3) points and (G,) uint8 classes filling the unobserved cells (NaN in ``median``) of a
    `ground_heights` grid within ``radius`` of an observed one; see the module docstring."""
    from scipy.ndimage import distance_transform_edt

    seen = ~np.isnan(median)
    if not seen.any():
        return np.zeros((0, 3)), np.zeros(0, np.uint8)
    dist, (ni, nj) = distance_transform_edt(~seen, return_indices=True)
    fi, fj = np.nonzero(~seen & (dist * cell <= radius))
    if not len(fi):
        return np.zeros((0, 3)), np.zeros(0, np.uint8)
    si, sj = ni[fi, fj], nj[fi, fj]
    sub = np.array([0.25, 0.75]) * cell
    ox, oy = np.meshgrid(sub, sub, indexing="ij")
    ox, oy = ox.ravel(), oy.ravel()
    x = (lo_xy[0] + fi[:, None] * cell + ox[None, :]).ravel()
    y = (lo_xy[1] + fj[:, None] * cell + oy[None, :]).ravel()
    z = np.repeat(median[si, sj], len(ox))
    return np.stack([x, y, z], axis=1), np.repeat(cls[si, sj], len(ox))


def nearest_filled(values: np.ndarray) -> np.ndarray:
    """A BEV grid with each NaN cell set to the value of the nearest non-NaN cell (all NaN: unchanged)."""
    from scipy.ndimage import distance_transform_edt

    missing = np.isnan(values)
    if missing.all() or not missing.any():
        return values
    _, (ni, nj) = distance_transform_edt(missing, return_indices=True)
    return values[ni, nj]


def below_ground(points: np.ndarray, lowest: np.ndarray, lo_xy: np.ndarray, cell: float, margin: float) -> np.ndarray:
    """(N,) bool: points more than ``margin`` below the ground of their BEV cell: the lowest flat point
    seen in it, or in the nearest cell where one was seen (a surface reconstruction closes the ground
    from below, where no sensor looks)."""
    lowest = nearest_filled(lowest)
    ij = np.floor((points[:, :2] - lo_xy) / cell).astype(np.int64)
    ok = np.all((ij >= 0) & (ij < np.asarray(lowest.shape)), axis=1)
    out = np.zeros(len(points), bool)
    z0 = lowest[ij[ok, 0], ij[ok, 1]]
    out[np.flatnonzero(ok)] = np.nan_to_num(z0, nan=-np.inf) - points[ok, 2] > margin
    return out
