"""The prediction file: what a model's predict step writes and ``tacocc-eval`` reads.

One ``<token>.npz`` per keyframe (``token`` is the nuScenes sample token) in a run's prediction folder,
written with ``numpy.savez_compressed`` (format in ``docs/prediction_format.md``):

- ``labels``: (X, Y, Z) uint8 on the label grid (200 x 200 x 16 for nuScenes), values 0 (free) .. 16.
  255 (ignore) is a property of the labels, never of a prediction, so it is rejected.
- ``k_values`` + ``k_counts`` (optional, together): the histogram of the adaptive fuser's chosen k over
  the sample's non-empty query voxels: ``k_counts[i]`` queries chose ``k_values[i]``.
- ``latency_ms``, ``peak_memory_mb`` (optional): the sample's inference time and peak accelerator
  memory (MiB, as ``torch.cuda.max_memory_allocated() / 2**20`` reports it).
- ``format_version``: 1.

The reader rejects anything else with a one-line ``DataError`` naming the file. It lives in the
library (not in ``eval``) so that the model can write the format without importing the evaluation suite.
"""

from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional, Union

import numpy as np

from .errors import DataError
from .grid import GridSpec
from .io import atomic_path

PathLike = Union[str, Path]
KHistogram = Union[Mapping[int, int], np.ndarray]

FORMAT_VERSION = 1
SUFFIX = ".npz"
_REQUIRED = ("labels", "format_version")
_OPTIONAL = ("k_values", "k_counts", "latency_ms", "peak_memory_mb")
# A token becomes a file name: no separators, no leading dot (hidden files are in-progress writes).
_TOKEN_RE = re.compile(r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]*")


@dataclass(frozen=True)
class Prediction:
    """One sample's prediction as read from its file."""

    token: str
    labels: np.ndarray  # (X, Y, Z) uint8, 0..num_classes-1
    k_values: Optional[np.ndarray] = None  # (K,) int64, unique, ascending
    k_counts: Optional[np.ndarray] = None  # (K,) int64 >= 0
    latency_ms: Optional[float] = None
    peak_memory_mb: Optional[float] = None


def prediction_path(directory: PathLike, token: str) -> Path:
    """``<directory>/<token>.npz``; a token that cannot be a plain file name is refused."""
    if not isinstance(token, str) or not _TOKEN_RE.fullmatch(token):
        raise DataError(directory, f"token {token!r} cannot name a prediction file (letters, digits, '_', '-', '.')")
    return Path(directory) / f"{token}{SUFFIX}"


def k_histogram(k_hist: KHistogram, where: Optional[PathLike] = None) -> tuple:
    """A {k: count} mapping, or a 1-D integer array of each query's chosen k -> (k_values, k_counts),
    both (K,) int64, k ascending, entries with zero count dropped."""
    if isinstance(k_hist, Mapping):
        items = sorted((int(k), int(c)) for k, c in k_hist.items())
        values = np.asarray([k for k, _ in items], dtype=np.int64)
        counts = np.asarray([c for _, c in items], dtype=np.int64)
    else:
        per_query = np.asarray(k_hist)
        if per_query.ndim != 1 or not (np.issubdtype(per_query.dtype, np.integer) or per_query.size == 0):
            raise DataError(
                where,
                f"k_hist must be a {{k: count}} mapping or a 1-D integer array of per-query k, "
                f"got {per_query.dtype} of shape {per_query.shape}",
            )
        values, counts = np.unique(per_query.astype(np.int64), return_counts=True)
        counts = counts.astype(np.int64)
    if np.any(values < 0) or np.any(counts < 0):
        raise DataError(where, "k values and counts must be non-negative")
    keep = counts > 0
    return values[keep], counts[keep]


def _check_scalar(value: Optional[float], name: str, where: PathLike) -> Optional[float]:
    if value is None:
        return None
    v = float(value)
    if not np.isfinite(v) or v < 0:
        raise DataError(where, f"{name} must be a finite number >= 0, got {value!r}")
    return v


def write_prediction(
    directory: PathLike,
    token: str,
    labels: np.ndarray,
    k_hist: Optional[KHistogram] = None,
    latency_ms: Optional[float] = None,
    peak_mem_mb: Optional[float] = None,
    *,
    num_classes: int,
) -> Path:
    """Write ``<directory>/<token>.npz`` atomically and return its path.

    ``labels``: (X, Y, Z) integers 0..num_classes-1 (stored as uint8). ``k_hist``: a {k: count} mapping
    or a 1-D array of per-query chosen k (see ``k_histogram``). ``latency_ms`` / ``peak_mem_mb``: this
    sample's inference time and peak memory (MiB).
    """
    path = prediction_path(directory, token)
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise DataError(path, f"labels must be 3-D (X, Y, Z), got shape {labels.shape}", token)
    if not np.issubdtype(labels.dtype, np.integer):
        raise DataError(path, f"labels must be integers, got dtype {labels.dtype}", token)
    if labels.size and (labels.min() < 0 or labels.max() >= num_classes):
        bad = np.unique(labels[(labels < 0) | (labels >= num_classes)])[:5].tolist()
        raise DataError(path, f"labels must be 0..{num_classes - 1}, found {bad}", token)
    arrays = {"labels": labels.astype(np.uint8), "format_version": np.int64(FORMAT_VERSION)}
    if k_hist is not None:
        arrays["k_values"], arrays["k_counts"] = k_histogram(k_hist, path)
    for name, value in (("latency_ms", latency_ms), ("peak_memory_mb", peak_mem_mb)):
        v = _check_scalar(value, name, path)
        if v is not None:
            arrays[name] = np.float64(v)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
    return path


def read_prediction(path: PathLike, grid: GridSpec, num_classes: int) -> Prediction:
    """Read and validate one prediction file (shape ``grid.shape``, uint8, values 0..num_classes-1).
    Every problem is a ``DataError`` naming the file."""
    path = Path(path)
    token = path.name[: -len(SUFFIX)] if path.name.endswith(SUFFIX) else path.name
    if not path.is_file():
        raise DataError(path, "prediction file not found", token)
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {key: npz[key] for key in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise DataError(path, f"cannot read prediction file ({type(exc).__name__}: {exc})", token) from None
    unknown = sorted(set(data) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise DataError(path, f"unknown arrays {unknown}; allowed: {', '.join(_REQUIRED + _OPTIONAL)}", token)
    for key in _REQUIRED:
        if key not in data:
            raise DataError(path, f"missing array {key!r}", token)
    if data["format_version"].shape != () or int(data["format_version"]) != FORMAT_VERSION:
        raise DataError(path, f"format_version must be {FORMAT_VERSION}, got {data['format_version'].tolist()}", token)

    labels = data["labels"]
    if labels.dtype != np.uint8:
        raise DataError(path, f"labels must be uint8, got {labels.dtype}", token)
    if labels.shape != tuple(grid.shape):
        raise DataError(path, f"labels have shape {labels.shape}, the grid is {tuple(grid.shape)}", token)
    if labels.size and labels.max() >= num_classes:
        bad = np.unique(labels[labels >= num_classes])[:5].tolist()
        raise DataError(path, f"labels must be 0..{num_classes - 1} (255 is for ground truth only), found {bad}", token)

    k_values = k_counts = None
    if ("k_values" in data) != ("k_counts" in data):
        raise DataError(path, "k_values and k_counts must be given together", token)
    if "k_values" in data:
        k_values, k_counts = data["k_values"], data["k_counts"]
        if k_values.ndim != 1 or k_counts.shape != k_values.shape:
            raise DataError(
                path, f"k_values {k_values.shape} and k_counts {k_counts.shape} must be 1-D of one length", token
            )
        if not (np.issubdtype(k_values.dtype, np.integer) and np.issubdtype(k_counts.dtype, np.integer)):
            raise DataError(path, f"k_values/k_counts must be integers, got {k_values.dtype}/{k_counts.dtype}", token)
        k_values, k_counts = k_values.astype(np.int64), k_counts.astype(np.int64)
        if np.any(k_values < 0) or np.any(k_counts < 0) or len(np.unique(k_values)) != len(k_values):
            raise DataError(path, "k_values must be unique and >= 0, k_counts >= 0", token)
        order = np.argsort(k_values)
        k_values, k_counts = k_values[order], k_counts[order]

    scalars = {}
    for name in ("latency_ms", "peak_memory_mb"):
        if name in data:
            if data[name].shape != () or not np.issubdtype(data[name].dtype, np.number):
                raise DataError(
                    path, f"{name} must be a number, got {data[name].dtype} of shape {data[name].shape}", token
                )
            scalars[name] = _check_scalar(data[name].item(), name, path)
    return Prediction(token, labels, k_values, k_counts, scalars.get("latency_ms"), scalars.get("peak_memory_mb"))
