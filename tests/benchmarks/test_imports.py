"""Every name a benchmark script imports from this project exists.

Benchmarks import inside their functions (so that `--help` is instant), which hides a renamed or removed
name until someone runs the whole benchmark: these tests read each script's imports, function bodies
included, and resolve them without running the script."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path
from typing import List, Tuple

import pytest

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"
OURS = ("tacocc", "tacocc_prep", "tacocc_eval")


def project_imports(source: str) -> List[Tuple[str, str, int]]:
    """(module, name, line) for each `from <ours>... import name` anywhere in ``source``, and
    (module, "", line) for each `import <ours>...`."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] in OURS:
                found += [(node.module, alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.Import):
            found += [(a.name, "", node.lineno) for a in node.names if a.name.split(".")[0] in OURS]
    return found


def test_project_imports_finds_imports_inside_functions():
    src = "import os\nfrom tacocc.x import a, b\ndef f():\n    from tacocc_prep.y import c\n    import tacocc_eval.z\n"
    assert sorted(project_imports(src)) == [
        ("tacocc.x", "a", 2),
        ("tacocc.x", "b", 2),
        ("tacocc_eval.z", "", 5),
        ("tacocc_prep.y", "c", 4),
    ]


@pytest.mark.parametrize("script", sorted(BENCHMARKS.glob("*.py")), ids=lambda p: p.name)
def test_benchmark_imports_resolve(script: Path):
    missing = []
    for module, name, line in project_imports(script.read_text()):
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            missing.append(f"{script.name}:{line}: import {module}: {exc}")
            continue
        if name and not hasattr(mod, name):
            try:  # a submodule imported by name
                importlib.import_module(f"{module}.{name}")
            except ImportError:
                missing.append(f"{script.name}:{line}: {module} has no {name}")
    assert not missing, "\n".join(missing)
