"""The named presets, in one place: for each, the model, the images prep writes and training's defaults.

A `Preset` ties together what has to agree for a run to work: the model config (`tacocc.model.config`),
the camera images the cache holds (height x width, the model's input size: prep reads it from here), the
label set, the prep shard size and the optimisation defaults (`tacocc.train.config`). Every command takes
``--preset NAME`` from `PRESETS`; training and prediction also accept ``NAME/ABLATION`` (``tiny/fix_k``).

| preset        | labels        | images (H x W) | lidar voxels (m)        | model                                  | training      |
|---------------|---------------|----------------|-------------------------|----------------------------------------|---------------|
| `tiny`        | nuscenes      | 144 x 256      | 0.25 x 0.25 x 0.5       | ResNet-18, 100 x 100 x 8 volume, CPU   | `tiny_train`  |
| `paper`       | nuscenes      | 896 x 1600     | 0.098 x 0.098 x 0.125   | ResNet-101, 128 x 128 x 16, rendering  | `paper_train` |
| `kitti`       | semantickitti | 112 x 384      | 0.2 x 0.2 x 0.4         | ResNet-18, 64 x 64 x 8, CPU            | `tiny_train`  |
| `kitti-paper` | semantickitti | 352 x 1216     | 0.05 x 0.05 x 0.1       | ResNet-101, 128 x 128 x 16, rendering  | `paper_train` |
| `occ3d`       | occ3d         | 144 x 256      | 0.2 x 0.2 x 0.4 (ego)   | the tiny model on Occ3D's ego grid     | `tiny_train`  |
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Callable, Dict, Sequence, Tuple

from .grid import GridSpec
from .labelsets import NUSCENES, OCC3D, SEMANTICKITTI
from .overrides import apply_overrides, split_override
from .train.config import TrainConfig, paper_train, tiny_train

if TYPE_CHECKING:  # the model's modules import torch; prep reads image sizes here without it
    from .model.config import TACOccConfig


@dataclass(frozen=True)
class Preset:
    """One named setting. ``model`` and ``train`` are functions returning a fresh config."""

    name: str
    labelset: str  # the label set (`tacocc.labelsets`) the cache holds and the model predicts
    image_hw: Tuple[int, int]  # (height, width) of the camera images prep writes and the model reads
    samples_per_shard: int  # keyframes per Parquet shard prep writes (a reader's unit of work)
    # the lidar branch's input grid (`LidarBranchConfig.input_grid`, tested equal), written here because prep
    # voxelizes on it and does not import torch
    lidar_grid: GridSpec
    model: Callable[[], "TACOccConfig"]
    train: Callable[[], TrainConfig]


def _tiny() -> "TACOccConfig":
    from .model.config import tiny

    return tiny()


def _paper() -> "TACOccConfig":
    from .model.config import paper

    return paper()


def _kitti() -> "TACOccConfig":
    from .model.config import kitti

    return kitti()


def _kitti_paper() -> "TACOccConfig":
    from .model.config import kitti_paper

    return kitti_paper()


def _occ3d() -> "TACOccConfig":
    from .model.config import occ3d

    return occ3d()


# the lidar grids span the label set's grid (SurroundOcc's in the keyframe lidar frame, the SSC benchmark's in
# the velodyne frame, Occ3D-nuScenes' in the ego frame)
_NUSCENES_RANGE = NUSCENES.grid.pc_range
_KITTI_RANGE = SEMANTICKITTI.grid.pc_range
_OCC3D_RANGE = OCC3D.grid.pc_range

PRESETS: Dict[str, Preset] = {
    "tiny": Preset("tiny", "nuscenes", (144, 256), 16, GridSpec(_NUSCENES_RANGE, (0.25, 0.25, 0.5)), _tiny, tiny_train),
    "paper": Preset(
        "paper",
        "nuscenes",
        (896, 1600),
        64,
        GridSpec(_NUSCENES_RANGE, (100 / 1024, 100 / 1024, 0.125)),
        _paper,
        paper_train,
    ),
    "kitti": Preset(
        "kitti", "semantickitti", (112, 384), 16, GridSpec(_KITTI_RANGE, (0.2, 0.2, 0.4)), _kitti, tiny_train
    ),
    "kitti-paper": Preset(
        "kitti-paper",
        "semantickitti",
        (352, 1216),
        64,
        GridSpec(_KITTI_RANGE, (0.05, 0.05, 0.1)),
        _kitti_paper,
        paper_train,
    ),
    "occ3d": Preset("occ3d", "occ3d", (144, 256), 16, GridSpec(_OCC3D_RANGE, (0.2, 0.2, 0.4)), _occ3d, tiny_train),
}

# the preset to suggest for a cache of each label set
PRESET_FOR_LABELSET: Dict[str, str] = {"nuscenes": "tiny", "semantickitti": "kitti", "occ3d": "occ3d"}


def preset_by_name(name: str) -> Preset:
    """``"tiny"`` -> its `Preset`; ``"tiny/fix_k"`` names the same preset (the ablation is the model's)."""
    base = name.partition("/")[0]
    if base not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: presets are {', '.join(PRESETS)}")
    return PRESETS[base]


def model_config(name: str) -> "TACOccConfig":
    """``tiny``, ``paper``, ... or a preset and an ablation joined by ``/`` (``tiny/fix_k``)."""
    preset = preset_by_name(name)
    ablation = name.partition("/")[2]
    cfg = preset.model()
    if ablation:
        from .model.config import ABLATIONS

        if ablation not in ABLATIONS:
            raise ValueError(f"unknown ablation {ablation!r} in {name!r}: ablations are {', '.join(ABLATIONS)}")
        cfg = ABLATIONS[ablation](cfg)
    return cfg


def train_config(name: str) -> TrainConfig:
    """The training defaults of a preset (``tiny/fix_k`` trains like ``tiny``)."""
    return preset_by_name(name).train()


def apply_run_overrides(
    model: "TACOccConfig", train: TrainConfig, overrides: Sequence[str]
) -> Tuple["TACOccConfig", TrainConfig]:
    """``--set`` for a run: a key naming a `TrainConfig` field (``lr=1e-3``) sets training, any other key is
    the model's (``head.max_refine=8192``, ``loss.lambda_pc=0.1``); the two configs share no field name."""
    train_fields = {f.name for f in fields(train)}
    train_items = [o for o in overrides if split_override(o)[0] in train_fields]
    model_items = [o for o in overrides if o not in train_items]
    return apply_overrides(model, model_items), apply_overrides(train, train_items)
