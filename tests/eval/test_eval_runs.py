"""Naming runs and taking stock of a prediction folder."""

from __future__ import annotations

import pytest

from tacocc.errors import DataError
from tacocc_eval.runs import PredictionRun, check_names, inventory, parse_run


def test_parse_run_forms(tmp_path):
    (tmp_path / "runA").mkdir()
    (tmp_path / "odd=name").mkdir()
    assert parse_run(str(tmp_path / "runA")) == PredictionRun("runA", tmp_path / "runA")
    assert parse_run(f"base={tmp_path / 'runA'}") == PredictionRun("base", tmp_path / "runA")
    assert parse_run(str(tmp_path / "odd=name")).name == "odd=name"  # an existing folder wins
    with pytest.raises(DataError, match="not found"):
        parse_run(str(tmp_path / "nope"))
    with pytest.raises(DataError, match="name"):
        parse_run(f"={tmp_path / 'runA'}")


def test_duplicate_names(tmp_path):
    with pytest.raises(DataError, match="NAME=DIR"):
        check_names([PredictionRun("x", tmp_path / "a"), PredictionRun("x", tmp_path / "b")])


def test_inventory(tmp_path):
    for name in ("t1.npz", "t3.npz", "other.npz", "notes.txt", ".t2.npz.tmp-123"):
        (tmp_path / name).write_bytes(b"")
    inv = inventory(PredictionRun("r", tmp_path), ["t1", "t2", "t3", "t4"])
    assert inv.present == {"t1", "t3"} and inv.missing == ("t2", "t4") and inv.extra == ("notes.txt", "other.npz")
    lines = inv.describe(PredictionRun("r", tmp_path))
    assert "2 of 4 samples" in lines[0] and "t2, t4" in lines[0] and "2 files" in lines[1]
