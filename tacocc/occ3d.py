"""Occ3D-nuScenes (the CVPR 2023 occupancy challenge's labels): the file format, its class indices, and
how they map to this project's.

Layout of a release (``Occpancy3D-nuScenes-V1.0/trainval/``)::

    gts/<scene name>/<sample token>/labels.npz   semantics, mask_lidar, mask_camera: uint8 (200, 200, 16)
    annotations.json                             train_split / val_split scene names, scene_infos

The grid is 200 x 200 x 16 voxels of 0.4 m over [-40, -40, -1, 40, 40, 5.4] m in the **ego** frame
(`tacocc.grid.occ3d_grid`). ``semantics`` uses the challenge's 18 indices: 0 others, 1..16 the nuScenes
classes in the usual order (barrier .. vegetation), 17 free. ``mask_lidar`` / ``mask_camera`` are 1 where
the accumulated lidar / the current cameras observed the voxel; the challenge scores the camera-visible
voxels only.

Inside tacocc (the cache, the model, ``tacocc-predict``'s files) every label set keeps free at index 0,
so the ``occ3d`` label set orders the same 18 classes as 0 free, 1..16 the nuScenes classes, 17 others:
the challenge's indices with 0 and 17 swapped (`from_challenge` / `to_challenge`, each the other's
inverse). Files in the challenge's own format are read and written with the challenge's indices.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

from .classes import CLASS_NAMES
from .errors import DataError
from .io import atomic_path

PathLike = Union[str, Path]

GRID_SHAPE: Tuple[int, int, int] = (200, 200, 16)
NUM_CLASSES = 18
OTHERS = 0  # the challenge's index of "others"
FREE = 17  # the challenge's index of "free"
# The challenge's class names by its index (nuScenes-lidarseg's 16 classes between others and free).
CHALLENGE_CLASS_NAMES: Tuple[str, ...] = ("others", *CLASS_NAMES[1:], "free")
MASKS = ("camera", "lidar", "none")
LABEL_ARRAYS = ("semantics", "mask_lidar", "mask_camera")
LABELS_FILE = "labels.npz"
ANNOTATIONS_FILE = "annotations.json"

# internal index -> challenge index (and back: the swap is its own inverse)
_SWAP = np.arange(256, dtype=np.uint8)
_SWAP[0], _SWAP[FREE] = FREE, 0
_SWAP.setflags(write=False)


def to_challenge(labels: np.ndarray) -> np.ndarray:
    """Labels in tacocc's ``occ3d`` order (0 free .. 17 others; 255 kept) -> the challenge's (0 others .. 17 free)."""
    return _SWAP[np.asarray(labels, dtype=np.uint8)]


def from_challenge(semantics: np.ndarray) -> np.ndarray:
    """The challenge's indices (0 others .. 17 free) -> tacocc's ``occ3d`` order (0 free .. 17 others)."""
    return _SWAP[np.asarray(semantics, dtype=np.uint8)]


@dataclass(frozen=True)
class Occ3DFrame:
    """One sample's ``labels.npz``: semantics in the challenge's indices, the two masks as bool."""

    semantics: np.ndarray  # (200, 200, 16) uint8, 0 others .. 17 free
    mask_lidar: np.ndarray  # (200, 200, 16) bool
    mask_camera: np.ndarray  # (200, 200, 16) bool

    def mask(self, which: str) -> Optional[np.ndarray]:
        """The voxels a ``camera`` / ``lidar`` evaluation scores; None for ``none`` (every voxel)."""
        if which not in MASKS:
            raise ValueError(f"mask must be one of {', '.join(MASKS)}, got {which!r}")
        return None if which == "none" else self.mask_camera if which == "camera" else self.mask_lidar


def labels_path(root: PathLike, scene: str, token: str) -> Path:
    """``<root>/gts/<scene>/<token>/labels.npz``."""
    return Path(root) / "gts" / scene / token / LABELS_FILE


def _check_volume(path: Path, name: str, arr: np.ndarray, token: Optional[str]) -> None:
    if arr.shape != GRID_SHAPE:
        raise DataError(path, f"{name} has shape {arr.shape}, Occ3D-nuScenes voxels are {GRID_SHAPE}", token)


def read_labels(path: PathLike, token: Optional[str] = None) -> Occ3DFrame:
    """Read and check one ``labels.npz``; every problem is a one-line ``DataError`` naming the file:
    missing file, not an npz, a missing array, a shape other than 200 x 200 x 16, ``semantics`` not
    uint8 or outside 0..17, a mask that is not 0/1."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "no Occ3D labels for this sample (expected gts/<scene>/<token>/labels.npz)", token)
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = set(npz.files)
            missing = [n for n in LABEL_ARRAYS if n not in names]
            if missing:
                raise DataError(
                    path,
                    f"missing array {missing[0]!r} (an Occ3D labels.npz holds "
                    f"{', '.join(LABEL_ARRAYS)}; it has {', '.join(sorted(names)) or 'none'})",
                    token,
                )
            arrays = {n: npz[n] for n in LABEL_ARRAYS}
    except DataError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise DataError(path, f"cannot read labels ({type(exc).__name__}: {exc})", token) from None
    sem = arrays["semantics"]
    _check_volume(path, "semantics", sem, token)
    if sem.dtype != np.uint8:
        raise DataError(path, f"semantics must be uint8, got {sem.dtype}", token)
    if sem.max() > FREE:
        bad = np.unique(sem[sem > FREE])[:5].tolist()
        raise DataError(path, f"semantics must be 0..{FREE} (0 others, 17 free), found {bad}", token)
    masks = []
    for name in ("mask_lidar", "mask_camera"):
        m = arrays[name]
        _check_volume(path, name, m, token)
        if m.dtype != np.bool_ and not np.issubdtype(m.dtype, np.integer):
            raise DataError(path, f"{name} must be uint8 0/1 (or bool), got {m.dtype}", token)
        if m.dtype != np.bool_ and ((m != 0) & (m != 1)).any():
            raise DataError(
                path, f"{name} must hold only 0 and 1, found {np.unique(m[(m != 0) & (m != 1)])[:5].tolist()}", token
            )
        masks.append(m.astype(bool))
    return Occ3DFrame(sem, masks[0], masks[1])


def deterministic_npz(arrays: Dict[str, np.ndarray]) -> bytes:
    """The bytes of an ``np.savez_compressed`` archive whose zip members carry a fixed date, so that the
    same arrays always give the same bytes (numpy stamps the time of writing)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def write_labels(path: PathLike, semantics: np.ndarray, mask_lidar: np.ndarray, mask_camera: np.ndarray) -> Path:
    """Write a ``labels.npz`` as the release does (uint8 arrays), atomically and byte-reproducibly."""
    arrays = {
        "semantics": np.asarray(semantics, np.uint8),
        "mask_lidar": np.asarray(mask_lidar, np.uint8),
        "mask_camera": np.asarray(mask_camera, np.uint8),
    }
    for name, arr in arrays.items():
        if arr.shape != GRID_SHAPE:
            raise ValueError(f"{name} must have shape {GRID_SHAPE}, got {arr.shape}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(deterministic_npz(arrays))
    return Path(path)


# --- the release's folders -------------------------------------------------------------------------
def resolve_root(path: PathLike) -> Path:
    """The folder that holds ``gts/`` (and ``annotations.json``): ``path`` itself, or its parent when
    ``path`` is the ``gts`` folder. A DataError when neither holds one."""
    p = Path(path)
    if (p / "gts").is_dir():
        return p
    if p.name == "gts" and p.is_dir():
        return p.parent
    raise DataError(p, "no gts/ folder here (give the Occ3D folder that holds gts/ and annotations.json)")


def read_annotations(root: PathLike) -> Optional[dict]:
    """``<root>/annotations.json`` as {"splits": {name: [scenes]}, "scenes": {scene: [tokens in time order]}},
    or None when the release has none. The release's keys are ``train_split``, ``val_split`` and
    ``scene_infos`` ({scene: {token: {...}}}, tokens in time order)."""
    path = Path(root) / ANNOTATIONS_FILE
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DataError(path, f"cannot read annotations ({type(exc).__name__}: {exc})") from None
    if not isinstance(doc, dict):
        raise DataError(path, "must be a JSON object with train_split, val_split and scene_infos")
    splits = {k[: -len("_split")]: v for k, v in doc.items() if k.endswith("_split")}
    for name, scenes in splits.items():
        if not isinstance(scenes, list) or not all(isinstance(s, str) for s in scenes):
            raise DataError(path, f"{name}_split must be a list of scene names")
    infos = doc.get("scene_infos", {})
    if not isinstance(infos, dict) or not all(isinstance(v, dict) for v in infos.values()):
        raise DataError(path, "scene_infos must map scene names to {sample token: info}")
    return {"splits": splits, "scenes": {scene: list(frames) for scene, frames in infos.items()}}


def scan_gts(root: PathLike) -> Dict[str, List[str]]:
    """{scene: [sample tokens]} from the folders under ``<root>/gts`` (tokens sorted by name: the folders
    carry no time)."""
    gts = Path(root) / "gts"
    return {
        scene.name: sorted(t.name for t in scene.iterdir() if t.is_dir())
        for scene in sorted(gts.iterdir())
        if scene.is_dir()
    }


# --- predictions -----------------------------------------------------------------------------------
def read_occ3d_prediction(path: PathLike, grid=None, num_classes: int = NUM_CLASSES):
    """One ``<token>.npz`` prediction on the Occ3D grid -> a `tacocc.predictions.Prediction` with labels
    in tacocc's ``occ3d`` order. Two formats are read:

    - the challenge's: an array ``semantics`` (or the single unnamed ``arr_0`` that the challenge
      toolkit's ``format_results`` writes with ``np.savez_compressed(path, pred)``), integers 0..17 in
      the challenge's indices (0 others, 17 free);
    - tacocc's own prediction file (``labels`` + ``format_version``, `tacocc.predictions`), already in
      tacocc's order.
    """
    from .grid import occ3d_grid
    from .predictions import SUFFIX, Prediction, read_prediction

    grid = grid or occ3d_grid()
    path = Path(path)
    token = path.name[: -len(SUFFIX)] if path.name.endswith(SUFFIX) else path.name
    if not path.is_file():
        raise DataError(path, "prediction file not found", token)
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = list(npz.files)
            if "labels" in names:
                arr = None
            elif "semantics" in names or names == ["arr_0"]:
                arr = npz["semantics" if "semantics" in names else "arr_0"]
            else:
                raise DataError(
                    path,
                    f"neither an Occ3D prediction (an array 'semantics') nor a tacocc one ('labels'); "
                    f"it holds {', '.join(names) or 'nothing'}",
                    token,
                )
    except DataError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise DataError(path, f"cannot read prediction file ({type(exc).__name__}: {exc})", token) from None
    if arr is None:
        return read_prediction(path, grid, num_classes)
    if arr.shape != tuple(grid.shape):
        raise DataError(path, f"semantics have shape {arr.shape}, the grid is {tuple(grid.shape)}", token)
    if not np.issubdtype(arr.dtype, np.integer):
        raise DataError(path, f"semantics must be integers (class indices 0..{FREE}), got {arr.dtype}", token)
    if arr.size and (arr.min() < 0 or arr.max() > FREE):
        bad = np.unique(arr[(arr < 0) | (arr > FREE)])[:5].tolist()
        raise DataError(path, f"semantics must be 0..{FREE} (0 others, 17 free), found {bad}", token)
    return Prediction(token, from_challenge(arr.astype(np.uint8)))
