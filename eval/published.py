"""Published numbers for ``--compare-published``: the paper's tables (``published_tables.json``, a copy of
the paper's) and, for benchmarks the paper does not report, rows from other papers with their sources
(``published_occ3d.json``: Occ3D-nuScenes). Values are percentages (IoU), seconds and GB as printed."""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from typing import Any, Dict

PUBLISHED_FILE = "published_tables.json"
OTHER_FILES = ("published_occ3d.json",)


@lru_cache(maxsize=1)
def published_tables() -> Dict[str, Any]:
    """The paper's published-tables document with the other benchmarks' tables added (read once)."""
    files = resources.files(__package__)
    doc = json.loads(files.joinpath(PUBLISHED_FILE).read_text(encoding="utf-8"))
    for name in OTHER_FILES:
        doc.update(json.loads(files.joinpath(name).read_text(encoding="utf-8")))
    return doc


def paper_method(table: str = "nuscenes_val") -> str:
    """The row name the paper gives its own method in a per-class table (nuscenes_val, semantickitti_test)."""
    rows = published_tables()[table]["rows"]
    return next(r["method"] for r in rows if r["method"].startswith("TACOcc"))
