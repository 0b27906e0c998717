"""Argument types shared by the `tacocc-prep` subcommands."""

from __future__ import annotations

import argparse
from typing import Tuple


def image_size(text: str) -> Tuple[int, int]:
    """``"400x225"`` -> (400, 225): width, height."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 400x225, got {text!r}") from None
    return w, h
