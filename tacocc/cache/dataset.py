"""`CacheDataset`: a torch ``Dataset`` over the shards of a finished cache.

The index (which shard, row group and row holds each sample) comes from the manifest and the Parquet
footers alone; ``__getitem__`` reads one row group of one shard (a few samples), never a whole shard, and
keeps only the last row group it read, so memory stays flat however large the cache is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..errors import DataError
from ..grid import GridSpec
from .codec import decode_array, decode_columns, decode_jpeg, decode_mask, decode_voxel_mask
from .manifest import read_manifest
from .schema import POINT_COLUMNS, VOXEL_FEATURE_COLUMNS
from .shards import open_shard

# Every column a model or a user might want; training and prediction read fewer (tacocc/train/columns.py).
DEFAULT_COLUMNS: Tuple[str, ...] = (
    "sample_token",
    "scene_name",
    "split",
    "labelset",
    "timestamp",
    "points",
    "num_points",
    "voxel_coords",
    "voxel_counts",
    "voxel_features",
    "num_voxels",
    "camera_names",
    "images",
    "sky_masks",
    "image_size",
    "intrinsics",
    "lidar_to_camera",
    "lidar_to_image",
    "lidar_to_ego",
    "ego_to_global",
    "has_labels",
    "labels",
    "num_labels",
    "label_shape",
    "label_counts",
    "target_scene",
    "small_target_objects",
    "large_target_objects",
    "mask_lidar",
    "mask_camera",
)
VISIBILITY_MASKS = ("mask_lidar", "mask_camera")  # Occ3D's, when the cache holds them


@dataclass(frozen=True)
class _Location:
    shard: int
    row_group: int
    row: int


def decode_row(row: Dict[str, object], path: Optional[Path] = None) -> Dict[str, object]:
    """One cache row (a dict of Python values) -> numpy arrays with their shapes restored."""
    token = str(row.get("sample_token", ""))
    try:
        out: Dict[str, object] = {
            k: row[k]
            for k in ("sample_token", "scene_name", "split", "labelset", "timestamp", "target_scene")
            if k in row
        }
        if "points" in row:
            out["points"] = decode_columns(row["points"], "<f4", (row["num_points"], len(POINT_COLUMNS)))
        if "voxel_coords" in row:
            v = row["num_voxels"]
            out["voxel_coords"] = decode_columns(row["voxel_coords"], "<u2", (v, 3))
            out["voxel_counts"] = decode_array(row["voxel_counts"], "<i4", (v,))
            out["voxel_features"] = decode_columns(row["voxel_features"], "<f4", (v, len(VOXEL_FEATURE_COLUMNS)))
        if "images" in row:
            out["images"] = np.stack([decode_jpeg(b) for b in row["images"]])
            out["camera_names"] = list(row["camera_names"])
        if "sky_masks" in row:
            out["sky_masks"] = np.stack([decode_mask(b) for b in row["sky_masks"]])
        n_cam = len(row.get("camera_names", [])) or 6
        for key in ("intrinsics",):
            if key in row:
                out[key] = decode_array(row[key], "<f4", (n_cam, 3, 3))
        for key in ("lidar_to_camera", "lidar_to_image"):
            if key in row:
                out[key] = decode_array(row[key], "<f4", (n_cam, 4, 4))
        if "lidar_to_ego" in row:
            out["lidar_to_ego"] = decode_array(row["lidar_to_ego"], "<f4", (4, 4))
        if "ego_to_global" in row:
            out["ego_to_global"] = decode_array(row["ego_to_global"], "<f8", (4, 4))
        if "labels" in row and row.get("has_labels", True):
            shape = tuple(row["label_shape"])
            rows = decode_array(row["labels"], "<u2", (row["num_labels"], 4))
            dense = np.zeros(shape, np.uint8)
            dense[rows[:, 0], rows[:, 1], rows[:, 2]] = rows[:, 3]
            out["labels"] = dense
        for key in VISIBILITY_MASKS:
            if row.get(key):
                out[key] = decode_voxel_mask(row[key], tuple(row["label_shape"]))
        if "label_counts" in row:
            out["label_counts"] = np.asarray(row["label_counts"], np.int64)
        for key in ("image_size", "small_target_objects", "large_target_objects"):
            if key in row:
                out[key] = row[key]
    except (ValueError, IndexError) as exc:
        raise DataError(path, f"corrupt cache row ({exc})", token) from None
    return out


class CacheDataset(torch.utils.data.Dataset):
    """Samples of a cache, optionally one split, as dicts of numpy arrays (see `decode_row`).

    Only ``columns`` are read and decoded. A sample with the voxel columns also carries ``voxel_grid``,
    the `GridSpec` prep voxelized on (from the manifest; None when prep capped the points per voxel, so
    the voxels are not the lidar branch's). ``transform`` (e.g. `to_tensors`) runs on each decoded sample.
    """

    def __init__(
        self, cache_dir: Path, split: Optional[str] = None, columns: Sequence[str] = DEFAULT_COLUMNS, transform=None
    ) -> None:
        self.cache_dir = Path(cache_dir)
        self.manifest = read_manifest(self.cache_dir)
        self.columns = list(columns)
        if "split" not in self.columns:
            self.columns.append("split")
        self.transform = transform
        self.voxel_grid = cached_voxel_grid(self.manifest)
        self.files: List[Path] = [self.cache_dir / s["file"] for s in self.manifest["shards"]]
        self.index: List[_Location] = []
        self.tokens: List[str] = []
        for si, path in enumerate(self.files):
            if not path.is_file():
                raise DataError(path, "shard listed in the manifest is missing")
            pf = open_shard(path)
            # only the split and token columns are read here: one small column chunk per row group
            table = pf.read(columns=["sample_token", "split"])
            toks, splits = table.column("sample_token").to_pylist(), table.column("split").to_pylist()
            row0 = 0
            for rg in range(pf.metadata.num_row_groups):
                n = pf.metadata.row_group(rg).num_rows
                for r in range(n):
                    if split is None or splits[row0 + r] == split:
                        self.index.append(_Location(si, rg, r))
                        self.tokens.append(toks[row0 + r])
                row0 += n
        if split is not None and not self.index:
            raise DataError(self.cache_dir, f"no samples of split {split!r} in this cache")
        self._cached: Optional[Tuple[int, int, List[Dict[str, object]]]] = None
        self._open: Dict[int, object] = {}

    def __len__(self) -> int:
        return len(self.index)

    def _row_group(self, shard: int, rg: int) -> List[Dict[str, object]]:
        if self._cached is not None and self._cached[:2] == (shard, rg):
            return self._cached[2]
        pf = self._open.get(shard)
        if pf is None:
            # keep at most one open file per worker process (DataLoader workers each get a copy)
            self._open = {shard: open_shard(self.files[shard])}
            pf = self._open[shard]
        rows = pf.read_row_group(rg, columns=self.columns).to_pylist()
        self._cached = (shard, rg, rows)
        return rows

    def __getitem__(self, i: int) -> Dict[str, object]:
        if not 0 <= i < len(self.index):
            raise IndexError(i)
        loc = self.index[i]
        sample = decode_row(self._row_group(loc.shard, loc.row_group)[loc.row], self.files[loc.shard])
        if "voxel_coords" in sample:
            sample["voxel_grid"] = self.voxel_grid
        return self.transform(sample) if self.transform else sample

    def __getstate__(self):  # DataLoader workers: do not pickle open files or cached rows
        state = dict(self.__dict__)
        state["_cached"], state["_open"] = None, {}
        return state


def cached_voxel_grid(manifest: dict) -> Optional[GridSpec]:
    """The grid a cache's voxels lie on, from its manifest; None when prep capped the points per voxel
    (then the voxels are not what the lidar branch computes from the points)."""
    built = manifest.get("config", {})
    if "voxel_range" not in built or built.get("max_points_per_voxel") is not None:
        return None
    return GridSpec(tuple(built["voxel_range"]), tuple(built["voxel_size"]))


def to_tensors(sample: Dict[str, object]) -> Dict[str, object]:
    """Numpy arrays -> torch tensors: images become (6, 3, H, W) float in [0, 1]; labels int64; masks bool."""
    out: Dict[str, object] = {}
    for k, v in sample.items():
        if isinstance(v, np.ndarray):
            if k == "images":
                out[k] = torch.from_numpy(v).permute(0, 3, 1, 2).float().div_(255.0)
            elif k == "labels":
                out[k] = torch.from_numpy(v.astype(np.int64))
            else:
                out[k] = torch.from_numpy(np.ascontiguousarray(v))
        else:
            out[k] = v
    return out
