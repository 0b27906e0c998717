"""Errors raised on bad input. Each message names the file (or argument) and what is wrong."""

from __future__ import annotations

import os
from typing import Optional, Union

PathLike = Union[str, "os.PathLike[str]"]


class DataError(ValueError):
    """Bad input data: ``"<path>[ (sample <token>)]: <what is wrong>"`` on one line."""

    def __init__(self, path: Optional[PathLike], message: str, token: Optional[str] = None) -> None:
        self.path = None if path is None else os.fspath(path)
        self.token = token
        self.reason = message
        where = self.path if self.path is not None else "<input>"
        if token:
            where = f"{where} (sample {token})"
        super().__init__(f"{where}: {message}")
