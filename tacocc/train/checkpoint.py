"""Checkpoints: written atomically, with everything needed to continue a run exactly where it stopped
(model, optimiser, schedule, step, and the torch / numpy / python random states)."""

from __future__ import annotations

import random
import re
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch

from ..errors import DataError
from ..io import atomic_path

_NAME = re.compile(r"^step-(\d{8})\.pt$")


def checkpoint_path(run_dir: Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step-{step:08d}.pt"


def list_checkpoints(run_dir: Path) -> List[Path]:
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if _NAME.match(p.name))


def rng_state() -> Dict[str, object]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Dict[str, object]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(run_dir: Path, step: int, payload: Dict[str, object], keep: int = 3) -> Path:
    """Write ``step-XXXXXXXX.pt`` atomically and keep only the newest ``keep`` (the last good one is
    never removed before its successor is complete)."""
    path = checkpoint_path(run_dir, step)
    with atomic_path(path) as tmp:
        torch.save(dict(payload, step=step), tmp)
    for old in list_checkpoints(run_dir)[:-keep]:
        old.unlink()
    return path


def load_checkpoint(path: Path) -> Dict[str, object]:
    """A checkpoint as saved; a clear error naming the file for a missing, truncated or foreign one."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "checkpoint not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several types for truncated / corrupt zip files
        raise DataError(path, f"corrupt or unreadable checkpoint ({type(exc).__name__}: {exc})") from None
    needed = {"model", "optimizer", "scheduler", "step", "rng", "model_config", "train_config"}
    if not isinstance(payload, dict) or not needed <= set(payload):
        missing = sorted(needed - set(payload)) if isinstance(payload, dict) else sorted(needed)
        raise DataError(path, f"not a tacocc checkpoint (missing {', '.join(missing)})")
    return payload


def latest_checkpoint(run_dir: Path) -> Optional[Path]:
    found = list_checkpoints(run_dir)
    return found[-1] if found else None
