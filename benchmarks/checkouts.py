"""The import path that makes a source tree's packages importable under their installed names.

The folders `pipelines/` and `eval/` install as `tacocc_prep` and `tacocc_eval` (pyproject.toml). A script
that runs code from a tree that is not the installed one (a baseline checkout of a git ref, or a bare GPU
machine where the project is used through ``PYTHONPATH``) puts a folder of links first on the path:
`tacocc`, `tacocc_prep` and `tacocc_eval`, each pointing at the tree's folder, followed by the tree itself
(so that the older trees' absolute ``pipelines.`` imports resolve to the same files).
"""

from __future__ import annotations

import os
from pathlib import Path

INSTALLED_NAMES = {"tacocc": "tacocc", "tacocc_prep": "pipelines", "tacocc_eval": "eval"}


def tree_import_path(tree: Path, links: Path) -> str:
    """A ``PYTHONPATH`` value under which the installed names import from ``tree``; ``links`` is created."""
    tree = Path(tree).resolve()
    links.mkdir(parents=True, exist_ok=True)
    for name, folder in INSTALLED_NAMES.items():
        link = links / name
        if (tree / folder).is_dir() and not link.exists():
            link.symlink_to(tree / folder, target_is_directory=True)
    return os.pathsep.join([str(links), str(tree)])
