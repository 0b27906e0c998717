"""The paper's published numbers (a copy of ``paper/published_tables.json`` shipped with the package),
for ``--compare-published``. Values are percentages (IoU), seconds and GB as printed in the paper."""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from typing import Any, Dict

PUBLISHED_FILE = "published_tables.json"


@lru_cache(maxsize=1)
def published_tables() -> Dict[str, Any]:
    """The whole published-tables document (read once)."""
    text = resources.files(__package__).joinpath(PUBLISHED_FILE).read_text(encoding="utf-8")
    return json.loads(text)


def paper_method(table: str = "nuscenes_val") -> str:
    """The row name the paper gives its own method in a per-class table (nuscenes_val, semantickitti_test)."""
    rows = published_tables()[table]["rows"]
    return next(r["method"] for r in rows if r["method"].startswith("TACOcc"))
