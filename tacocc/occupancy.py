"""SurroundOcc-style occupancy label files: one ``.npy`` per keyframe, ``(N, 4)`` rows of
voxel indices x, y, z and the label, listing non-free voxels only.

On load, label 0 in the file (noise) becomes 255 (ignore) and every voxel not listed is 0 (free).
Released files differ in dtype, so any integer dtype is accepted; we write the smallest unsigned one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Union

import numpy as np

from .classes import NUM_CLASSES
from .errors import DataError
from .grid import GridSpec
from .io import atomic_path
from .labelsets import EMPTY, IGNORE

PathLike = Union[str, Path]

# The file's own label for a voxel the labelling marked as noise.
FILE_NOISE_LABEL = 0


def sparse_to_dense(rows: np.ndarray, grid: GridSpec, path: PathLike = None) -> np.ndarray:
    """(N, 4) file rows -> (X, Y, Z) uint8 dense labels (0 free, 1..16, 255 ignore). Validates rows."""
    rows = np.asarray(rows)
    if rows.ndim != 2 or rows.shape[1] != 4:
        raise DataError(path, f"label array must have shape (N, 4), got {rows.shape}")
    if not np.issubdtype(rows.dtype, np.integer):
        raise DataError(path, f"label array must be integers, got dtype {rows.dtype}")
    idx = rows[:, :3].astype(np.int64)
    inside = grid.contains_index(idx)
    if not inside.all():
        bad = idx[~inside][0]
        raise DataError(
            path, f"{int((~inside).sum())} voxel indices outside the grid {grid.shape}, e.g. {bad.tolist()}"
        )
    label = rows[:, 3].astype(np.int64)
    valid = (label >= 0) & (label < NUM_CLASSES)
    if not valid.all():
        raise DataError(path, f"labels must be 0..{NUM_CLASSES - 1}, found {np.unique(label[~valid])[:5].tolist()}")
    dense = np.full(grid.shape, EMPTY, dtype=np.uint8)
    label = np.where(label == FILE_NOISE_LABEL, IGNORE, label).astype(np.uint8)
    dense[idx[:, 0], idx[:, 1], idx[:, 2]] = label
    return dense


def dense_to_sparse(dense: np.ndarray) -> np.ndarray:
    """(X, Y, Z) dense labels -> (N, 4) file rows (ignore becomes the file's noise label 0),
    in the smallest unsigned dtype that holds the indices; rows sorted by x, y, z."""
    dense = np.asarray(dense)
    if dense.ndim != 3:
        raise ValueError(f"dense labels must be 3-D, got shape {dense.shape}")
    idx = np.argwhere(dense != EMPTY)
    lab = dense[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.int64)
    lab = np.where(lab == IGNORE, FILE_NOISE_LABEL, lab)
    dtype = np.uint8 if max(dense.shape) <= 256 else np.uint16
    return np.concatenate([idx, lab[:, None]], axis=1).astype(dtype)


def load_occupancy(path: PathLike, grid: GridSpec) -> np.ndarray:
    """Read one label file -> (X, Y, Z) uint8 dense labels. Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "label file not found")
    try:
        rows = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises several types for corrupt files
        raise DataError(path, f"cannot read label file ({type(exc).__name__}: {exc})") from None
    return sparse_to_dense(rows, grid, path)


def save_occupancy(path: PathLike, dense: np.ndarray) -> None:
    """Write dense labels as a SurroundOcc-style file (atomically: temporary name, then rename)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, dense_to_sparse(dense))


def label_path(occ_root: PathLike, lidar_filename: str) -> Path:
    """``<occ_root>/samples/<lidar file name>.npy`` for a keyframe's LIDAR_TOP file
    (``lidar_filename`` may be the devkit's ``samples/LIDAR_TOP/<name>`` path or just the name)."""
    return Path(occ_root) / "samples" / (Path(lidar_filename).name + ".npy")
