"""Atomic image and array writes whose bytes depend only on what is written (both layouts use them)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from tacocc.io import atomic_path, write_bytes_atomic


def imwrite_atomic(path: Path, image: np.ndarray, params: Optional[list] = None) -> None:
    import cv2

    ok, buf = cv2.imencode(path.suffix, image, params or [])
    if not ok:
        raise RuntimeError(f"{path}: could not encode image")
    write_bytes_atomic(path, buf.tobytes())


def npy_atomic(path: Path, arr: np.ndarray) -> None:
    # .npy, not .npz: a zip member carries the time of writing, and the same seed must give the same bytes
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, arr)
