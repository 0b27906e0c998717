"""What `pip install .` puts on the path: only the project's own top-level names, and its data files."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(ROOT)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    (path,) = out.glob("tacocc-*.whl")
    return path


def test_the_wheel_installs_only_the_projects_top_level_names(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"tacocc", "tacocc_prep", "tacocc_eval"}
    (top_level,) = [n for n in names if n.endswith(".dist-info/top_level.txt")] or [None]
    if top_level is not None:  # setuptools writes it; the installer does not need it
        assert set(zipfile.ZipFile(wheel).read(top_level).decode().split()) == top


def test_the_wheel_carries_the_modules_and_data_files(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for expected in (
        "tacocc/model/tacocc.py",
        "tacocc/data/semantickitti.json",
        "tacocc_prep/cli.py",
        "tacocc_prep/synth/nuscenes/write.py",
        "tacocc_prep/synth/semantickitti/write.py",
        "tacocc_prep/labels/run.py",
        "tacocc_prep/lidar/denoise.py",
        "tacocc_eval/cli.py",
        "tacocc_eval/published_tables.json",
        "tacocc_eval/published_occ3d.json",
    ):
        assert expected in names, expected
    assert not any(n.startswith(("pipelines/", "eval/", "tests/", "benchmarks/")) for n in names)


def test_prep_and_eval_import_their_own_modules_relatively():
    """So that each imports under its installed name and from a source tree alike (benchmarks/checkouts.py)."""
    import re

    absolute = re.compile(r"^\s*(from|import)\s+(pipelines|eval|tacocc_prep|tacocc_eval)(\.|\s)", re.M)
    offenders = [
        str(path.relative_to(ROOT))
        for folder in ("pipelines", "eval")
        for path in sorted((ROOT / folder).rglob("*.py"))
        if absolute.search(path.read_text())
    ]
    assert offenders == []
