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


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default, except where there is none to show (None, False) or the help says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default in (None, False) or "default" in (action.help or ""):
            return action.help or ""
        return super()._get_help_string(action)
