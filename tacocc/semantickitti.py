"""SemanticKITTI semantic scene completion (SSC): the 20 classes, the label maps and the file formats.

Layout of a sequence (``<root>/sequences/XX/``): ``velodyne/NNNNNN.bin`` (float32 x, y, z, remission),
``image_2/NNNNNN.png``, ``calib.txt`` (``P2``, ``Tr``: 3 x 4 each), ``poses.txt`` (one 3 x 4 camera-0 pose
per scan) and, for every 5th scan, ``voxels/NNNNNN.{bin,label,invalid,occluded}`` on the 256 x 256 x 32
grid at 0.2 m over [0, -25.6, -2, 51.2, 25.6, 4.4] m in the velodyne frame (x forward, y left, z up).
``.bin`` / ``.invalid`` / ``.occluded`` are bit-packed (8 voxels per byte, most significant bit first);
``.label`` is one little-endian uint16 raw label id per voxel. Voxel (i, j, k) is element
``(i * 256 + j) * 32 + k`` of the flat file.

The raw ids go to the 20 SSC classes through ``learning_map`` (shipped as data in
``tacocc/data/semantickitti.json``, copied from the SemanticKITTI API's ``semantic-kitti.yaml``). As in
the SSC benchmark, raw 0 stays 0 (empty), every other raw id that the map sends to 0 (outlier,
other-structure, other-object) becomes 255 (ignore), and so does every voxel flagged invalid.
Submissions go back through ``learning_map_inv`` to raw ids.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Dict, Optional, Tuple, Union

import numpy as np

from .errors import DataError
from .grid import semantickitti_grid

PathLike = Union[str, Path]

GRID_SHAPE: Tuple[int, int, int] = semantickitti_grid().shape  # 256 x 256 x 32; the label set's grid
NUM_VOXELS: int = GRID_SHAPE[0] * GRID_SHAPE[1] * GRID_SHAPE[2]
PACKED_BYTES: int = NUM_VOXELS // 8
NUM_CLASSES: int = 20  # empty + 19 semantic classes
# The split of the SSC benchmark (MonoScene, SSCNet): 08 is the validation sequence, 11-21 the test set.
DEFAULT_SPLITS: Dict[str, Tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"),
    "val": ("08",),
    "test": tuple(f"{i:02d}" for i in range(11, 22)),
}


@lru_cache(maxsize=1)
def _table() -> dict:
    with open(Path(__file__).parent / "data" / "semantickitti.json", "r", encoding="utf-8") as f:
        return json.load(f)


def class_names() -> Tuple[str, ...]:
    """The 20 SSC classes: ``empty`` then car ... traffic-sign (indices 0..19)."""
    return tuple(_table()["classes"])


def palette() -> Tuple[Tuple[int, int, int], ...]:
    """RGB colours of the 20 classes (the SemanticKITTI API's colour map; empty is white)."""
    return tuple(tuple(c) for c in _table()["palette_rgb"])  # type: ignore[misc]


def learning_map() -> Dict[int, int]:
    """raw label id -> SSC class (0..19), exactly as in semantic-kitti.yaml."""
    return {int(k): int(v) for k, v in _table()["learning_map"].items()}


def learning_map_inv() -> Dict[int, int]:
    """SSC class (0..19) -> raw label id."""
    return {int(k): int(v) for k, v in _table()["learning_map_inv"].items()}


@lru_cache(maxsize=1)
def remap_lut() -> np.ndarray:
    """(65536,) int16 lookup raw id -> SSC label (0 empty, 1..19, 255 ignore); -1 for ids not in the map."""
    from .labelsets import IGNORE  # labelsets imports this module

    lut = np.full(65536, -1, dtype=np.int16)
    for raw, cls in learning_map().items():
        lut[raw] = IGNORE if cls == 0 else cls
    lut[0] = 0  # only 'unlabeled' is empty space; the other ids mapped to 0 are unknown, not free
    lut.setflags(write=False)
    return lut


@lru_cache(maxsize=1)
def inverse_lut() -> np.ndarray:
    """(256,) uint16 lookup SSC class -> raw id for submissions; 255 (never predicted) -> raw 0."""
    lut = np.zeros(256, dtype=np.uint16)
    for cls, raw in learning_map_inv().items():
        lut[cls] = raw
    lut.setflags(write=False)
    return lut


def remap_labels(raw: np.ndarray, path: Optional[PathLike] = None) -> np.ndarray:
    """Raw uint16 ids (any shape) -> uint8 SSC labels; a raw id outside the map is a DataError."""
    out = remap_lut()[np.asarray(raw, dtype=np.uint16)]
    if (out < 0).any():
        bad = np.unique(np.asarray(raw)[out < 0])[:5].tolist()
        raise DataError(path, f"label ids {bad} are not SemanticKITTI raw ids (tacocc/data/semantickitti.json)")
    return out.astype(np.uint8)


def labels_to_raw(labels: np.ndarray) -> np.ndarray:
    """SSC labels 0..19 (any shape) -> uint16 raw ids (the submission format)."""
    labels = np.asarray(labels)
    if labels.size and (labels.min() < 0 or labels.max() >= NUM_CLASSES):
        raise ValueError(f"SSC labels must be 0..{NUM_CLASSES - 1}, found {labels.min()}..{labels.max()}")
    return inverse_lut()[labels.astype(np.uint8)]


# --- bit packing -----------------------------------------------------------------------------------
def pack_bits(mask: np.ndarray) -> np.ndarray:
    """Boolean voxels (any shape, C order) -> uint8, 8 voxels per byte, first voxel in the top bit."""
    flat = np.asarray(mask).reshape(-1)
    if flat.size % 8:
        raise ValueError(f"pack_bits needs a multiple of 8 voxels, got {flat.size}")
    return np.packbits(flat.astype(bool), bitorder="big")


def unpack_bits(packed: np.ndarray, shape: Tuple[int, ...] = GRID_SHAPE) -> np.ndarray:
    """uint8 packed bytes -> bool array of ``shape`` (inverse of :func:`pack_bits`)."""
    packed = np.asarray(packed, dtype=np.uint8).reshape(-1)
    n = int(np.prod(shape))
    if packed.size * 8 != n:
        raise ValueError(f"{packed.size} packed bytes hold {packed.size * 8} voxels, expected {n} for {shape}")
    return np.unpackbits(packed, bitorder="big").astype(bool).reshape(shape)


# --- voxel files -----------------------------------------------------------------------------------
def read_packed(path: PathLike, shape: Tuple[int, int, int] = GRID_SHAPE) -> np.ndarray:
    """A ``.bin`` / ``.invalid`` / ``.occluded`` voxel file -> (X, Y, Z) bool. DataError on a bad size."""
    path = Path(path)
    expected = int(np.prod(shape)) // 8
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise DataError(path, f"cannot read: {exc.strerror or exc}") from None
    if data.size != expected:
        raise DataError(path, f"{data.size} bytes, expected {expected} (bit-packed {'x'.join(map(str, shape))} voxels)")
    return unpack_bits(data, shape)


def read_raw_label(path: PathLike, shape: Tuple[int, int, int] = GRID_SHAPE) -> np.ndarray:
    """A voxel ``.label`` file -> (X, Y, Z) uint16 raw ids. DataError on a bad size."""
    path = Path(path)
    expected = int(np.prod(shape))
    try:
        data = np.fromfile(path, dtype="<u2")
    except OSError as exc:
        raise DataError(path, f"cannot read: {exc.strerror or exc}") from None
    if data.size != expected or path.stat().st_size != 2 * expected:
        raise DataError(
            path,
            f"{path.stat().st_size} bytes, expected {2 * expected} (uint16 per voxel of {'x'.join(map(str, shape))})",
        )
    return data.reshape(shape)


def load_ssc_labels(
    label_path: PathLike, invalid_path: Optional[PathLike] = None, shape: Tuple[int, int, int] = GRID_SHAPE
) -> np.ndarray:
    """``.label`` (+ ``.invalid``) -> (X, Y, Z) uint8 SSC labels, 255 where unknown or invalid."""
    from .labelsets import IGNORE

    labels = remap_labels(read_raw_label(label_path, shape), label_path)
    if invalid_path is not None:
        labels[read_packed(invalid_path, shape)] = IGNORE
    return labels


def write_raw_label(path: PathLike, raw: np.ndarray) -> None:
    """(X, Y, Z) uint16 raw ids -> a ``.label`` file (atomic)."""
    from .io import write_bytes_atomic

    write_bytes_atomic(Path(path), np.ascontiguousarray(raw, dtype="<u2").tobytes())


def write_packed(path: PathLike, mask: np.ndarray) -> None:
    """(X, Y, Z) bool -> a bit-packed voxel file (atomic)."""
    from .io import write_bytes_atomic

    write_bytes_atomic(Path(path), pack_bits(mask).tobytes())


# --- calibration and poses -------------------------------------------------------------------------
def read_calib(path: PathLike) -> Dict[str, np.ndarray]:
    """``calib.txt`` -> {"P2": (3, 4), "Tr": (4, 4) velodyne -> camera 0, ...} (all keys found)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(path, f"cannot read: {exc.strerror or exc}") from None
    out: Dict[str, np.ndarray] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, values = line.partition(":")
        try:
            nums = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            raise DataError(path, f"line {n}: {key.strip()!r} has a value that is not a number") from None
        if not sep or nums.size != 12:
            raise DataError(path, f"line {n}: expected 'KEY: 12 numbers' (a 3 x 4 matrix), got {line[:40]!r}")
        mat = nums.reshape(3, 4)
        out[key.strip()] = np.vstack([mat, [0, 0, 0, 1]]) if key.strip() == "Tr" else mat
    for key in ("P2", "Tr"):
        if key not in out:
            raise DataError(path, f"no {key} line (SemanticKITTI calib.txt holds P0..P3 and Tr)")
    return out


def read_poses(path: PathLike) -> np.ndarray:
    """``poses.txt`` -> (N, 4, 4) float64 camera-0 poses (scan i's camera 0 in scan 0's camera 0)."""
    path = Path(path)
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise DataError(path, f"cannot parse poses: {exc}") from None
    if rows.shape[1] != 12:
        raise DataError(path, f"{rows.shape[1]} numbers per line, expected 12 (a 3 x 4 pose)")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses


def velodyne_to_camera2(calib: Dict[str, np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
    """calib -> (K (3, 3), lidar_to_camera (4, 4)) for the left colour camera (image_2).

    ``P2 = K [I | t]`` in rectified camera-0 coordinates, so camera 2 sits at ``-t`` and
    ``lidar_to_camera = [I | t] Tr``; then ``K @ lidar_to_camera[:3] == P2 @ Tr`` exactly.
    """
    P2, Tr = calib["P2"], calib["Tr"]
    K = P2[:, :3].copy()
    t = np.linalg.solve(K, P2[:, 3])
    shift = np.eye(4)
    shift[:3, 3] = t
    return K, shift @ Tr


def format_calib(P: Dict[str, np.ndarray], Tr: np.ndarray) -> str:
    """Write calib.txt's text: ``P0..P3`` (3 x 4) then ``Tr`` (velodyne -> camera 0, 3 x 4)."""
    lines = [
        f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(P[k]).reshape(-1)[:12]) for k in ("P0", "P1", "P2", "P3")
    ]
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.asarray(Tr)[:3, :4].reshape(-1)))
    return "\n".join(lines) + "\n"


def read_splits(path: Optional[PathLike] = None) -> Dict[str, list]:
    """``{"train": ["00", ...], "val": [...], "test": [...]}`` from a JSON file, or the SSC benchmark's
    split (:data:`DEFAULT_SPLITS`) when ``path`` is None."""
    if path is None:
        return {k: list(v) for k, v in DEFAULT_SPLITS.items()}
    path = Path(path)
    try:
        splits = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DataError(path, f"cannot read the split file ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise DataError(path, f"not valid JSON ({exc})") from None
    if not isinstance(splits, dict) or not all(
        isinstance(v, list) and all(isinstance(s, str) for s in v) for v in splits.values()
    ):
        raise DataError(path, 'must map split names to lists of sequence names, e.g. {"val": ["08"]}')
    return splits


def frame_token(sequence: str, frame: int) -> str:
    """The sample token of a scan: ``"08_000125"`` (sequence, scan id)."""
    return f"{sequence}_{frame:06d}"


def split_token(token: str) -> Tuple[str, int]:
    """``"08_000125"`` -> ("08", 125)."""
    seq, sep, frame = token.rpartition("_")
    if not sep or not frame.isdigit():
        raise ValueError(f"{token!r} is not a SemanticKITTI token (SEQ_FRAME, e.g. 08_000125)")
    return seq, int(frame)


def __getattr__(name: str):
    # `from tacocc.semantickitti import IGNORE` as before; the value lives in tacocc.labelsets, which
    # imports this module (so this one cannot import it at the top)
    if name == "IGNORE":
        from .labelsets import IGNORE

        return IGNORE
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
