"""bench_gpu.py --dry-run: the CUDA check's code on the CPU at tiny sizes, so that it keeps working where no
GPU is (every stage runs; what a GPU would add is its speed and bf16)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
STAGES = [
    "environment",
    "tests",
    "op:knn",
    "op:voxelize",
    "op:sparse_conv",
    "op:lss_pool",
    "op:rasterize",
    "op:spconv",
    "train",
    "infer fp32",
]


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_gpu.py"), *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )


def test_dry_run_on_a_cache_runs_every_stage(synth_cache, tmp_path):
    res = _run("--dry-run", "--cache", synth_cache, "--out", tmp_path / "check")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    report = json.loads((tmp_path / "check" / "report.json").read_text())
    assert report["ok"] and report["dry_run"] and report["config"] == "tiny"
    assert [r["stage"] for r in report["rows"]] == STAGES
    train = next(r for r in report["rows"] if r["stage"] == "train")
    assert len(train["losses"]) == 2 and train["timing"]["steps"] == 2
    infer = next(r for r in report["rows"] if r["stage"] == "infer fp32")
    assert len(infer["latency_s"]) == 3  # the synthetic cache's 3 val keyframes, through tacocc-predict
    assert "| op:rasterize | yes |" in (tmp_path / "check" / "report.md").read_text()


@pytest.mark.slow  # trains a few steps
def test_dry_run_without_a_cache_trains_on_a_fabricated_batch(tmp_path):
    res = _run("--dry-run", "--skip", "tests", "ops", "--steps", "1", "--out", tmp_path / "check")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    rows = json.loads((tmp_path / "check" / "report.json").read_text())["rows"]
    assert [r["stage"] for r in rows] == ["environment", "train", "infer fp32"]
    assert "fabricated batch" in rows[1]["summary"]


def test_without_a_gpu_it_says_so(monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")  # no GPU visible, also on a GPU machine
    res = _run("--out", "/dev/null/never")
    assert res.returncode == 2 and "no CUDA device" in res.stderr and "--dry-run" in res.stderr
