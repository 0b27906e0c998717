"""`TACOccConfig` and its presets. A preset is a function returning a config; an ablation is a function
from a config to a config. Preset names map to these functions in `tacocc.presets.PRESETS` (beside each
preset's image size and training defaults), ablation names to theirs in `ABLATIONS`.

- ``tiny``: fits a CPU (2 cores): 144 x 256 images, ResNet-18, a 100 x 100 x 8 volume (1 m x 1 m x 1 m),
  32 channels per modality, k in 1..4, cascade 2 to the 200 x 200 x 16 label grid.
- ``paper``: the published setting: 896 x 1600 images, ResNet-101, a 128 x 128 x 16 volume, k in 1..4,
  cascade ratio 2 (256 x 256 x 32, resampled to 200 x 200 x 16).
- ``kitti`` / ``kitti-paper``: SemanticKITTI (one camera, the 256 x 256 x 32 SSC grid, 20 classes) at the
  CPU and the published size.
- ``occ3d``: Occ3D-nuScenes (18 classes on its 200 x 200 x 16 grid at 0.4 m in the ego frame) at the tiny
  size; ``LossConfig.visibility_mask = "camera"`` (``tacocc-train --loss-mask camera``) supervises the
  camera-visible voxels only, as the Occ3D baselines train.

Ablations (paper Tab. 3 and 4): ``base`` (no fusion: Concat(F_I, F_L)), ``fix_k`` (k = 4 for every query;
Co-Occ's fixed neighbourhood), ``dynamic_k`` (the full fuser), ``k1`` ``k2`` ``k3`` (fixed k), ``k1-2``
``k1-3`` ``k1-4`` (dynamic k over those candidates), ``l_rgb`` (dynamic k + the rendering module with
L_rgb only) and ``l_pc`` (+ L_pc: the full TACOcc). ``paper`` includes the rendering module; ``tiny``
does not (it costs about 11% of a CPU step): ``tiny/l_pc`` is the full model at the tiny size.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Dict, Optional, Tuple

from ..labelsets import NUSCENES, OCC3D, SEMANTICKITTI, LabelSet, labelset_by_name
from ..overrides import from_dict
from ..presets import PRESETS
from .fuser import FuserConfig
from .head import HeadConfig
from .image_branch import ImageBranchConfig, paper_image_branch, tiny_image_branch
from .lidar_branch import LidarBranchConfig, paper_lidar_branch, tiny_lidar_branch
from .rendering import RenderingConfig, paper_rendering, tiny_rendering

VISIBILITY_MASKS = ("none", "camera", "lidar")
RENDERING_PRESETS: Dict[str, Callable[[], RenderingConfig]] = {"tiny": tiny_rendering, "paper": paper_rendering}


@dataclass(frozen=True)
class LossConfig:
    lovasz: bool = True
    scal: bool = False  # MonoScene's geo/sem scal terms
    coarse_weight: float = 1.0  # the head's coarse stage, supervised on its whole grid (OpenOccupancy: 1)
    coarse_labels: str = (
        "occupied"  # how labels reach the coarse grid: "nearest" or "occupied" (head.downsample_labels)
    )
    depth_weight: float = 0.0  # LSS depth supervised by the lidar (0: off)
    lambda_pc: float = 0.2  # the paper's total loss: (1 - lambda) L_occ + lambda L_pc
    class_weights: bool = True  # CE weights from the training split's label frequencies
    # Occ3D: which voxels supervise the occupancy terms: "none" (all), or only those the cached "camera"
    # (or "lidar") visibility mask marks, the others ignored, as the Occ3D baselines' use_mask
    visibility_mask: str = "none"

    def __post_init__(self) -> None:
        if self.visibility_mask not in VISIBILITY_MASKS:
            raise ValueError(
                f"visibility_mask must be one of {', '.join(VISIBILITY_MASKS)}, got {self.visibility_mask!r}"
            )


@dataclass(frozen=True)
class TACOccConfig:
    name: str
    pc_range: Tuple[float, ...]
    label_voxel: Tuple[float, ...]
    image: ImageBranchConfig
    lidar: LidarBranchConfig
    fuser: FuserConfig
    head: HeadConfig
    loss: LossConfig = field(default_factory=LossConfig)
    rendering: Optional[RenderingConfig] = None  # the volume rendering module (training only); None: off
    labelset: str = "nuscenes"  # the classes and label grid it predicts (tacocc/labelsets.py)
    # the size of the rendering module an ablation row (l_rgb, l_pc) adds to a config without one
    rendering_preset: str = "tiny"

    def __post_init__(self) -> None:
        if self.rendering_preset not in RENDERING_PRESETS:
            raise ValueError(
                f"{self.name}: rendering_preset must be one of {', '.join(RENDERING_PRESETS)}, "
                f"got {self.rendering_preset!r}"
            )
        vol = self.image.grid.shape
        if tuple(vol) != tuple(self.lidar.out_shape):
            raise ValueError(f"{self.name}: image volume {vol} and lidar volume {self.lidar.out_shape} must match")
        if self.image.context_channels != self.fuser.channels or self.lidar.out_channels != self.fuser.channels:
            raise ValueError(
                f"{self.name}: image context ({self.image.context_channels}) and lidar output "
                f"({self.lidar.out_channels}) channels must equal the fuser's ({self.fuser.channels})"
            )
        # the grid may differ from the label set's (a custom range); the classes may not
        ls = labelset_by_name(self.labelset)
        if self.head.num_classes != ls.num_classes:
            raise ValueError(
                f"{self.name}: the head predicts {self.head.num_classes} classes, {ls.name} labels have {ls.num_classes}"
            )
        if self.head.in_channels != self.fuser.out_channels:
            raise ValueError(
                f"{self.name}: head input {self.head.in_channels} != fuser output {self.fuser.out_channels}"
            )

    @property
    def volume_shape(self) -> Tuple[int, int, int]:
        return tuple(self.lidar.out_shape)  # type: ignore[return-value]

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TACOccConfig":
        """The config back from its `to_dict()` form (as stored in checkpoints and run folders); fields
        added since a checkpoint was written take their defaults."""
        return from_dict(cls, d)


# Coarse voxels refined per sample in training at the paper's size: 262k fine voxels of the 2.1M fine
# grid (OpenOccupancy samples 15k-30k coarse voxels of ratio 4, 1-2M fine voxels, on its larger grid).
PAPER_MAX_REFINE = 32768


def _assemble(
    name: str,
    image: ImageBranchConfig,
    lidar: LidarBranchConfig,
    fuser: FuserConfig,
    head: HeadConfig,
    loss: LossConfig,
    rendering: Optional[RenderingConfig] = None,
    labelset: LabelSet = NUSCENES,
    rendering_preset: str = "tiny",
) -> TACOccConfig:
    grid = labelset.grid
    head = replace(head, in_channels=fuser.out_channels, label_shape=grid.shape, num_classes=labelset.num_classes)
    return TACOccConfig(
        name,
        grid.pc_range,
        grid.voxel_size,
        image,
        lidar,
        fuser,
        head,
        loss,
        rendering,
        labelset.name,
        rendering_preset,
    )


def tiny() -> TACOccConfig:
    c = 32
    return _assemble(
        "tiny",
        tiny_image_branch(context_channels=c, image_size=PRESETS["tiny"].image_hw, voxel_size=(1.0, 1.0, 1.0)),
        replace(tiny_lidar_branch(), out_shape=(100, 100, 8), channels=(16, 32, 32), out_channels=c),
        FuserConfig(channels=c, mode="dynamic", k_candidates=(1, 2, 3, 4)),
        HeadConfig(channels=32, blocks=1, cascade_ratio=2, fine_hidden=64),
        LossConfig(),
    )


def paper() -> TACOccConfig:
    c = 128
    return _assemble(
        "paper",
        paper_image_branch(context_channels=c, image_size=PRESETS["paper"].image_hw),
        replace(paper_lidar_branch(), out_channels=c),
        FuserConfig(channels=c, mode="dynamic", k_candidates=(1, 2, 3, 4), hidden=128),
        HeadConfig(channels=128, blocks=3, cascade_ratio=2, fine_hidden=128, max_refine=PAPER_MAX_REFINE),
        LossConfig(),
        paper_rendering(),
        rendering_preset="paper",
    )


def kitti() -> TACOccConfig:
    """SemanticKITTI on a CPU: image_2 at 112 x 384, ResNet-18, a 64 x 64 x 8 volume (0.8 m voxels) over
    the SSC range, 32 channels per modality, k in 1..4, cascade 4 to the 256 x 256 x 32 label grid."""
    c, grid = 32, SEMANTICKITTI.grid
    return _assemble(
        "kitti",
        tiny_image_branch(
            context_channels=c, image_size=PRESETS["kitti"].image_hw, pc_range=grid.pc_range, voxel_size=(0.8, 0.8, 0.8)
        ),
        replace(
            tiny_lidar_branch(), pc_range=grid.pc_range, out_shape=(64, 64, 8), channels=(16, 32, 32), out_channels=c
        ),
        FuserConfig(channels=c, mode="dynamic", k_candidates=(1, 2, 3, 4)),
        HeadConfig(channels=32, blocks=1, cascade_ratio=4, fine_hidden=64),
        # nearest sampling of 4 x 4 x 4 blocks misses most of a 0.2 m thick road; keep every occupied block
        LossConfig(coarse_labels="occupied"),
        labelset=SEMANTICKITTI,
    )


def kitti_paper() -> TACOccConfig:
    """SemanticKITTI at the paper's model size: 352 x 1216 images, ResNet-101, a 128 x 128 x 16 volume
    (0.4 m) over the SSC range, cascade 2 to 256 x 256 x 32, with the rendering module."""
    c, grid = 128, SEMANTICKITTI.grid
    return _assemble(
        "kitti-paper",
        paper_image_branch(
            context_channels=c,
            image_size=PRESETS["kitti-paper"].image_hw,
            pc_range=grid.pc_range,
            voxel_size=(0.4, 0.4, 0.4),
        ),
        replace(paper_lidar_branch(), pc_range=grid.pc_range, out_channels=c),
        FuserConfig(channels=c, mode="dynamic", k_candidates=(1, 2, 3, 4), hidden=128),
        HeadConfig(channels=128, blocks=3, cascade_ratio=2, fine_hidden=128, max_refine=PAPER_MAX_REFINE),
        LossConfig(coarse_labels="occupied"),
        paper_rendering(),
        labelset=SEMANTICKITTI,
        rendering_preset="paper",
    )


def occ3d() -> TACOccConfig:
    """Occ3D-nuScenes on a CPU: the tiny model over Occ3D's 80 x 80 x 6.4 m grid in the ego frame: a
    100 x 100 x 8 volume (0.8 m voxels), cascade 2 to the 200 x 200 x 16 labels, 18 classes."""
    c, grid = 32, OCC3D.grid
    return _assemble(
        "occ3d",
        tiny_image_branch(
            context_channels=c, image_size=PRESETS["occ3d"].image_hw, pc_range=grid.pc_range, voxel_size=(0.8, 0.8, 0.8)
        ),
        replace(
            tiny_lidar_branch(), pc_range=grid.pc_range, out_shape=(100, 100, 8), channels=(16, 32, 32), out_channels=c
        ),
        FuserConfig(channels=c, mode="dynamic", k_candidates=(1, 2, 3, 4)),
        HeadConfig(channels=32, blocks=1, cascade_ratio=2, fine_hidden=64),
        LossConfig(),
        labelset=OCC3D,
    )


def _fusion(cfg: TACOccConfig, suffix: str, **fuser) -> TACOccConfig:
    """A fusion row of Tab. 3 / 4: the fuser changed, no rendering module."""
    f = replace(cfg.fuser, **fuser)
    return replace(
        cfg, name=f"{cfg.name}-{suffix}", fuser=f, head=replace(cfg.head, in_channels=f.out_channels), rendering=None
    )


def _rendering(cfg: TACOccConfig, suffix: str, rgb: bool, pc: bool) -> TACOccConfig:
    """A rendering row of Tab. 3: dynamic k plus the module with L_rgb (and L_pc)."""
    base = _fusion(cfg, suffix, mode="dynamic", k_candidates=(1, 2, 3, 4))
    preset = cfg.rendering or RENDERING_PRESETS[cfg.rendering_preset]()
    return replace(base, rendering=replace(preset, rgb=rgb, pc=pc))


ABLATIONS: Dict[str, Callable[[TACOccConfig], TACOccConfig]] = {
    "base": lambda c: _fusion(c, "base", mode="none"),
    "fix_k": lambda c: _fusion(c, "fix_k", mode="fixed", fixed_k=4),
    "dynamic_k": lambda c: _fusion(c, "dynamic_k", mode="dynamic", k_candidates=(1, 2, 3, 4)),
    "k1": lambda c: _fusion(c, "k1", mode="fixed", fixed_k=1),
    "k2": lambda c: _fusion(c, "k2", mode="fixed", fixed_k=2),
    "k3": lambda c: _fusion(c, "k3", mode="fixed", fixed_k=3),
    "k1-2": lambda c: _fusion(c, "k1-2", mode="dynamic", k_candidates=(1, 2)),
    "k1-3": lambda c: _fusion(c, "k1-3", mode="dynamic", k_candidates=(1, 2, 3)),
    "k1-4": lambda c: _fusion(c, "k1-4", mode="dynamic", k_candidates=(1, 2, 3, 4)),
    "l_rgb": lambda c: _rendering(c, "l_rgb", rgb=True, pc=False),
    "l_pc": lambda c: _rendering(c, "l_pc", rgb=True, pc=True),
}


def config_by_name(name: str) -> TACOccConfig:
    """``tiny``, ``paper``, or a preset and an ablation joined by ``/`` (``tiny/fix_k``): `tacocc.presets`."""
    from ..presets import model_config  # the presets import this module

    return model_config(name)
