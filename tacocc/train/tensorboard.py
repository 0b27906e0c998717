"""TensorBoard logs of a training run, beside its ``log.csv`` (``<run>/tensorboard/``).

What is written: every logged step the loss terms (``loss/...``), the learning rate and the samples per
second (``train/...``) and the histogram of the k the fuser chose over the step's queries
(``fuser/chosen_k``); every ``image_every`` steps a bird's-eye picture of the labels beside the coarse
stage's prediction (``prediction/labels_left_coarse_right``) and, with the rendering module, the input
views above the views rendered from the Gaussians after the inner loop (``rendering/real_top_rendered_bottom``).

``tensorboard`` is an optional dependency (``pip install tensorboard``); ``--tensorboard auto`` (the
default) writes the logs when it imports and says once that it does not otherwise.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np
from torch import Tensor

from ..labelsets import EMPTY, IGNORE, labelset_by_name

TENSORBOARD_MODES = ("auto", "on", "off")


class TensorBoardUnavailable(RuntimeError):
    """``--tensorboard on`` without an importable tensorboard."""


def tensorboard_unavailable_reason() -> Optional[str]:
    """``None`` when ``torch.utils.tensorboard`` can write event files, else why not."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - an import failure of any kind means "not here"
        return f"{type(exc).__name__}: {exc}"
    return None


def top_down(labels: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """(X, Y, Z) class indices -> (Y, X, 3) uint8: the colour of the top-most occupied voxel of each column
    (+x right, +y up as in the synthetic world's pictures), white where a column is empty."""
    occupied = (labels != EMPTY) & (labels != IGNORE)
    Z = labels.shape[2]
    top = Z - 1 - np.argmax(occupied[:, :, ::-1], axis=2)  # highest occupied z per column
    cls = np.take_along_axis(labels, top[:, :, None], axis=2)[:, :, 0]
    rgb = palette[np.clip(cls, 0, len(palette) - 1)]
    rgb[~occupied.any(2)] = 255
    return np.ascontiguousarray(rgb.transpose(1, 0, 2)[::-1])


class TensorBoardLog:
    """Writes a run's TensorBoard events; one per process that logs (the main DDP rank)."""

    def __init__(self, log_dir: Path, labelset: str = "nuscenes", purge_step: Optional[int] = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step)
        self.palette = np.asarray(labelset_by_name(labelset).palette, dtype=np.uint8)

    def scalars(self, step: int, row: Dict[str, float]) -> None:
        for key, value in row.items():
            if key == "step":
                continue
            tag = f"train/{key}" if key in ("lr", "samples_per_s") else f"loss/{key}"
            self.writer.add_scalar(tag, value, step)

    def chosen_k(self, step: int, k: Optional[Tensor]) -> None:
        if k is not None and k.numel():
            values = k.detach().float().cpu()
            # one bin per integer k: edges at the half-integers
            self.writer.add_histogram(
                "fuser/chosen_k", values, step, bins=np.arange(0.5, float(values.max()) + 1.0, 1.0)
            )

    def prediction(self, step: int, labels: Tensor, coarse_logits: Tensor) -> None:
        """Sample 0's labels and the coarse stage's classes, both from above, side by side."""
        lab = labels[0].detach().cpu().numpy()
        pred = coarse_logits[0].detach().argmax(0).cpu().numpy()
        left = top_down(lab, self.palette)
        right = top_down(pred, self.palette)
        if right.shape != left.shape:  # the coarse grid is smaller: nearest upsampling to the label picture
            ys = (np.arange(left.shape[0]) * right.shape[0]) // left.shape[0]
            xs = (np.arange(left.shape[1]) * right.shape[1]) // left.shape[1]
            right = right[ys][:, xs]
        gap = np.full((left.shape[0], 4, 3), 255, np.uint8)
        self.writer.add_image(
            "prediction/labels_left_coarse_right", np.concatenate([left, gap, right], 1), step, dataformats="HWC"
        )

    def rendering(self, step: int, result) -> None:
        """A `tacocc.model.rendering.RenderResult` kept with its images: sample 0's views."""
        from ..model.rendering import render_grid

        if result is None or result.rendered is None:
            return
        canvas = render_grid(result.rendered[0], result.target[0], result.valid[0])
        self.writer.add_image("rendering/real_top_rendered_bottom", canvas, step, dataformats="HWC")

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def open_tensorboard(
    mode: str, run_dir: Path, labelset: str, purge_step: Optional[int] = None, say=print
) -> Optional[TensorBoardLog]:
    """``mode`` "on" (an error when tensorboard is missing), "auto" (when it imports) or "off"."""
    if mode not in TENSORBOARD_MODES:
        raise ValueError(f"tensorboard must be one of {TENSORBOARD_MODES}, got {mode!r}")
    if mode == "off":
        return None
    reason = tensorboard_unavailable_reason()
    if reason is not None:
        if mode == "on":
            raise TensorBoardUnavailable(
                f"--tensorboard on: tensorboard does not import ({reason}); pip install tensorboard"
            )
        say(
            "tacocc-train: tensorboard is not installed, writing log.csv only (pip install tensorboard for event files)"
        )
        return None
    return TensorBoardLog(Path(run_dir) / "tensorboard", labelset, purge_step)


__all__ = [
    "TensorBoardLog",
    "TensorBoardUnavailable",
    "open_tensorboard",
    "tensorboard_unavailable_reason",
    "top_down",
    "TENSORBOARD_MODES",
]
