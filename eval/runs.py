"""A run under evaluation: a name and a folder of ``<token>.npz`` prediction files, and what the folder
holds against the split's tokens (missing predictions, extra files).

Hidden files (a leading dot) are ignored: ``tacocc.io.atomic_path`` writes under such a name first, so
one left behind by a killed writer is an unfinished file, and its sample is reported missing.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, List, Sequence, Tuple

from tacocc.errors import DataError
from tacocc.predictions import SUFFIX

MISSING_POLICIES = ("error", "empty", "skip")


@dataclass(frozen=True)
class PredictionRun:
    name: str
    directory: Path


@dataclass(frozen=True)
class Inventory:
    """Which of the split's tokens have a prediction file, and what else the folder holds."""

    present: frozenset
    missing: Tuple[str, ...]  # in the split's order
    extra: Tuple[str, ...]  # file names, sorted

    def describe(self, run: PredictionRun, limit: int = 5) -> List[str]:
        lines = []
        if self.missing:
            lines.append(
                f"run {run.name!r}: {len(self.missing)} of {len(self.missing) + len(self.present)} samples have "
                f"no prediction in {run.directory}, e.g. {', '.join(self.missing[:limit])}"
            )
        if self.extra:
            lines.append(
                f"run {run.name!r}: {len(self.extra)} files in {run.directory} are not predictions of this "
                f"split (ignored), e.g. {', '.join(self.extra[:limit])}"
            )
        return lines


def parse_run(spec: str) -> PredictionRun:
    """``DIR`` or ``NAME=DIR``; an existing folder called ``spec`` wins over the ``NAME=`` reading.
    The default name is the folder's name."""
    if not os.path.isdir(spec) and "=" in spec:
        name, directory = spec.split("=", 1)
        if not name:
            raise DataError(spec, "--pred NAME=DIR needs a name before '='")
    else:
        directory, name = spec, Path(spec).resolve().name
    path = Path(directory)
    if not path.is_dir():
        raise DataError(path, "prediction folder not found")
    return PredictionRun(name, path)


def check_names(runs: Sequence[PredictionRun]) -> None:
    seen = {}
    for run in runs:
        if run.name in seen:
            raise DataError(
                run.directory, f"run name {run.name!r} is also used by {seen[run.name]}; name them with --pred NAME=DIR"
            )
        seen[run.name] = run.directory


def inventory(run: PredictionRun, tokens: Iterable[str]) -> Inventory:
    """Compare the folder's files with the split's tokens (one directory listing)."""
    tokens = list(tokens)
    files = {e.name for e in os.scandir(run.directory) if not e.name.startswith(".")}
    wanted = {f"{t}{SUFFIX}": t for t in tokens}
    present = frozenset(wanted[f] for f in files if f in wanted)
    missing = tuple(t for t in tokens if t not in present)
    extra = tuple(sorted(f for f in files if f not in wanted))
    return Inventory(present, missing, extra)
