"""Where the ground truth comes from: a small interface and its SurroundOcc-files implementation.

A label source lists the keyframe tokens of a split, in a fixed order, and gives each one's dense labels
on the label grid and its scene name. ``NuScenesOccLabels`` reads SurroundOcc label files
(``<occ_root>/samples/<LIDAR_TOP file name>.npy``) and maps tokens to files from the nuScenes tables with
the ``json`` module (not nuscenes-devkit, which the evaluation must not need). A source over the Parquet
cache implements the same three methods.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List, Optional, Protocol, Sequence, Tuple, Union, runtime_checkable

import numpy as np

from tacocc.errors import DataError
from tacocc.grid import GridSpec
from tacocc.occupancy import label_path, load_occupancy

PathLike = Union[str, Path]
LIDAR_KEYFRAME_PREFIX = "samples/LIDAR_TOP/"
ALL_SCENES = "all"  # the split name that means every scene of the version, no splits.json needed


@runtime_checkable
class LabelSource(Protocol):
    """Ground truth for one split."""

    description: str  # one line for reports, e.g. "SurroundOcc files under ... (v1.0-trainval, val)"

    def tokens(self) -> Sequence[str]:
        """The split's keyframe (sample) tokens, in a fixed order."""

    def labels(self, token: str) -> np.ndarray:
        """(X, Y, Z) uint8 dense labels: 0 free, 1..C-1, 255 ignore."""

    def scene(self, token: str) -> str:
        """The name of the scene the keyframe belongs to."""


def _read_table(dataroot: Path, version: str, name: str) -> List[dict]:
    path = dataroot / version / f"{name}.json"
    if not path.is_file():
        raise DataError(path, f"nuScenes table {name}.json not found")
    try:
        with open(path, "r", encoding="utf-8") as f:
            table = json.load(f)
    except (OSError, ValueError) as exc:
        raise DataError(path, f"cannot read table ({type(exc).__name__}: {exc})") from None
    if not isinstance(table, list):
        raise DataError(path, f"a nuScenes table must be a JSON list, got {type(table).__name__}")
    return table


def split_scene_names(dataroot: PathLike, version: str, split: str) -> Optional[List[str]]:
    """Scene names of ``split`` from ``<dataroot>/<version>/splits.json`` ({split: [scene names]});
    None for ``split == 'all'``."""
    if split == ALL_SCENES:
        return None
    path = Path(dataroot) / version / "splits.json"
    if not path.is_file():
        raise DataError(
            path,
            f"splits file not found (needed for split {split!r}; '--split all' uses every scene). "
            "For the official splits write it from the devkit: json.dump(nuscenes.utils.splits."
            "create_splits_scenes(), open(PATH, 'w'))",
        )
    try:
        splits = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DataError(path, f"cannot read splits ({type(exc).__name__}: {exc})") from None
    if not isinstance(splits, dict) or split not in splits:
        known = sorted(splits) if isinstance(splits, dict) else []
        raise DataError(path, f"split {split!r} not in the splits file; it has {known}")
    names = splits[split]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise DataError(path, f"split {split!r} must be a list of scene names")
    return names


def keyframes(dataroot: PathLike, version: str, split: str) -> List[Tuple[str, str, str]]:
    """(sample token, scene name, LIDAR_TOP keyframe file name) of every sample of ``split``,
    ordered by scene (in the split's order) and then by timestamp."""
    root = Path(dataroot)
    scenes = _read_table(root, version, "scene")
    samples = _read_table(root, version, "sample")
    sample_data = _read_table(root, version, "sample_data")
    table_dir = root / version
    try:
        scene_name = {s["token"]: s["name"] for s in scenes}
        lidar: Dict[str, str] = {}
        for sd in sample_data:
            if sd["is_key_frame"] and sd["filename"].startswith(LIDAR_KEYFRAME_PREFIX):
                if sd["sample_token"] in lidar:
                    raise DataError(table_dir / "sample_data.json", "two LIDAR_TOP keyframes", sd["sample_token"])
                lidar[sd["sample_token"]] = sd["filename"]
        rows = [(s["token"], scene_name.get(s["scene_token"]), s["timestamp"]) for s in samples]
    except (KeyError, TypeError) as exc:
        raise DataError(table_dir, f"nuScenes table record lacks a field ({exc})") from None

    wanted = split_scene_names(root, version, split)
    if wanted is None:
        wanted = [s["name"] for s in scenes]
    unknown = sorted(set(wanted) - set(scene_name.values()))
    if unknown:
        raise DataError(
            table_dir / "scene.json",
            f"split {split!r} names {len(unknown)} scenes not in the table, e.g. {unknown[:3]}",
        )
    order = {name: i for i, name in enumerate(wanted)}
    chosen = sorted((r for r in rows if r[1] in order), key=lambda r: (order[r[1]], r[2], r[0]))
    out = []
    for token, scene, _ in chosen:
        if token not in lidar:
            raise DataError(table_dir / "sample_data.json", "sample has no LIDAR_TOP keyframe", token)
        out.append((token, scene, Path(lidar[token]).name))
    if not out:
        raise DataError(table_dir, f"split {split!r} has no samples")
    return out


class NuScenesOccLabels:
    """SurroundOcc label files of one nuScenes split (see the module docstring)."""

    def __init__(self, occ_root: PathLike, dataroot: PathLike, version: str, split: str, grid: GridSpec):
        self.occ_root = Path(occ_root)
        self.grid = grid
        rows = keyframes(dataroot, version, split)
        self._tokens = [t for t, _, _ in rows]
        self._scene = {t: s for t, s, _ in rows}
        self._path = {t: label_path(self.occ_root, f) for t, _, f in rows}
        missing = [t for t in self._tokens if not self._path[t].is_file()]
        if missing:  # fail before a long run, not at the first missing file
            raise DataError(
                self._path[missing[0]],
                f"label file not found ({len(missing)} of {len(self._tokens)} samples of split {split!r} have none)",
                missing[0],
            )
        self.description = f"SurroundOcc labels {self.occ_root} ({version}, split {split}, {len(self._tokens)} samples)"

    def tokens(self) -> Sequence[str]:
        return list(self._tokens)

    def labels(self, token: str) -> np.ndarray:
        return load_occupancy(self._path[token], self.grid)

    def scene(self, token: str) -> str:
        return self._scene[token]

    def label_file(self, token: str) -> Path:
        return self._path[token]


class CacheLabels:
    """The labels stored in a tacocc Parquet cache (``tacocc-prep nuscenes --out CACHE``), one split.

    Reads only the label columns of one row group at a time (``tacocc.cache.CacheDataset``), so memory
    stays flat; split ``all`` takes every sample of the cache.
    """

    COLUMNS = ("sample_token", "scene_name", "has_labels", "labels", "num_labels", "label_shape")

    def __init__(self, cache: PathLike, split: str, grid: GridSpec, mask: str = "none"):
        """``mask``: with Occ3D labels, score only the voxels the cached ``camera`` or ``lidar`` mask
        marks (the others become 255), or every voxel (``none``)."""
        from tacocc.cache.dataset import CacheDataset

        if mask not in ("camera", "lidar", "none"):
            raise ValueError(f"mask must be camera, lidar or none, got {mask!r}")
        self.mask_column = None if mask == "none" else f"mask_{mask}"
        columns = self.COLUMNS + ((self.mask_column,) if self.mask_column else ())
        self.dataset = CacheDataset(Path(cache), split=None if split == ALL_SCENES else split, columns=columns)
        self.labelset = self.dataset.manifest.get("labelset", "nuscenes")
        self.grid = grid
        self._row = {t: i for i, t in enumerate(self.dataset.tokens)}
        self._scene: Dict[str, str] = {}
        self.description = f"Parquet cache {cache} (split {split}, {len(self._row)} samples" + (
            f", mask {mask})" if self.mask_column else ")"
        )

    def tokens(self) -> Sequence[str]:
        return list(self.dataset.tokens)

    def unmasked(self, token: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """The cached labels and the visibility mask the evaluation applies (None: every voxel)."""
        sample = self.dataset[self._row[token]]
        if "labels" not in sample:
            raise DataError(self.dataset.cache_dir, "this sample has no labels (a test split): nothing to score", token)
        labels = sample["labels"]
        if labels.shape != self.grid.shape:
            raise DataError(
                self.dataset.cache_dir, f"cached labels have shape {labels.shape}, the grid is {self.grid.shape}", token
            )
        mask = None
        if self.mask_column:
            if self.mask_column not in sample:
                raise DataError(
                    self.dataset.cache_dir,
                    f"this sample has no {self.mask_column} (only Occ3D labels carry "
                    "visibility masks): use --mask none",
                    token,
                )
            mask = sample[self.mask_column]
        self._scene[token] = str(sample["scene_name"])
        return labels, mask

    def labels(self, token: str) -> np.ndarray:
        labels, mask = self.unmasked(token)
        return labels if mask is None else np.where(mask, labels, np.uint8(255))

    def scene(self, token: str) -> str:
        if token not in self._scene:
            self.labels(token)
        return self._scene[token]


class SemanticKittiLabels:
    """SemanticKITTI SSC voxel labels of one split read straight from the dataset:
    ``<root>/sequences/XX/voxels/NNNNNN.label`` remapped to the 20 classes, 255 where unlabelled or
    ``.invalid`` (as the SSC benchmark masks them). Tokens are ``XX_NNNNNN``; the scene is the sequence."""

    def __init__(
        self,
        root: PathLike,
        split: str,
        split_file: Optional[PathLike] = None,
        sequences: Optional[Sequence[str]] = None,
    ):
        from tacocc import semantickitti as kitti

        self.root = Path(root)
        if sequences:
            chosen = list(sequences)
        else:
            splits = kitti.read_splits(split_file)
            if split not in splits:
                raise DataError(split_file, f"no split {split!r} (has: {', '.join(splits)})")
            chosen = list(splits[split])
        self._label: Dict[str, Path] = {}
        self._scene: Dict[str, str] = {}
        for seq in chosen:
            vox = self.root / "sequences" / seq / "voxels"
            if not vox.is_dir():
                raise DataError(vox, f"sequence {seq}: no voxels/ folder")
            for path in sorted(vox.glob("*.label")):
                token = kitti.frame_token(seq, int(path.stem))
                self._label[token], self._scene[token] = path, seq
        if not self._label:
            raise DataError(
                self.root / "sequences",
                f"no voxels/*.label files in sequences {', '.join(chosen)} "
                "(the test set has no labels: score it on the benchmark server)",
            )
        self._tokens = list(self._label)
        self.description = (
            f"SemanticKITTI voxel labels {self.root} (sequences {', '.join(chosen)}, {len(self._tokens)} frames)"
        )

    def tokens(self) -> Sequence[str]:
        return list(self._tokens)

    def labels(self, token: str) -> np.ndarray:
        from tacocc.semantickitti import load_ssc_labels

        path = self._label[token]
        return load_ssc_labels(path, path.with_suffix(".invalid"))

    def scene(self, token: str) -> str:
        return self._scene[token]
