"""`TrainConfig`: the optimisation side of a run (the model side is `tacocc.model.config.TACOccConfig`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import List

from ..overrides import apply_overrides as _apply


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 600
    batch_size: int = 1  # per process
    lr: float = 2e-3
    weight_decay: float = 0.01
    warmup_steps: int = 30
    min_lr_ratio: float = 0.05  # cosine decay ends at lr * this
    grad_clip: float = 5.0
    amp: bool = True  # mixed precision (bf16/fp16) on CUDA only; CPU runs in float32
    checkpoint_every: int = 100
    log_every: int = 10
    seed: int = 0
    workers: int = 0  # DataLoader worker processes
    threads: int = 0  # torch CPU threads (0: torch's default); 1 is far faster on a machine shared with other jobs
    split: str = "train"
    tensorboard: str = "auto"  # event files in <run>/tensorboard: "auto" (when tensorboard imports), "on", "off"
    image_every: int = 100  # steps between the TensorBoard pictures
    # the lidar branch takes the voxels prep cached on its grid; false: it voxelizes the cached points (the
    # same input bit for bit, read and computed every step; for a cache whose voxels are on another grid)
    cached_voxels: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "image_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.warmup_steps < 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError("lr must be > 0, warmup_steps >= 0 and min_lr_ratio in [0, 1]")
        if self.tensorboard not in ("auto", "on", "off"):
            raise ValueError(f"--tensorboard must be auto, on or off, got {self.tensorboard!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def tiny_train() -> TrainConfig:
    """CPU, 2 cores: a few hundred steps of batch 1."""
    return TrainConfig()


def paper_train() -> TrainConfig:
    """The paper: AdamW, lr 1e-4, weight decay 0.01 (8 GPUs x batch 1 in the anchors' setting)."""
    return TrainConfig(
        steps=24 * 3517, batch_size=1, lr=1e-4, weight_decay=0.01, warmup_steps=500, checkpoint_every=2000, log_every=50
    )


def apply_overrides(cfg: TrainConfig, overrides: List[str]) -> TrainConfig:
    """``["lr=1e-3", "steps=50"]`` -> a new config; unknown keys and bad values are errors."""
    return _apply(cfg, overrides)
