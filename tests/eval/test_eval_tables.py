"""Tables from hand-made results, and each output format read back."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest

from tacocc.classes import SEMANTIC_CLASSES
from tacocc.grid import nuscenes_occ_grid
from tacocc_eval.efficiency import EfficiencySummary
from tacocc_eval.evaluate import EvalConfig, RunResult
from tacocc_eval.kfreq import KHist
from tacocc_eval.published import published_tables
from tacocc_eval.render import (
    format_cell,
    latex_escape,
    render_csv,
    render_latex,
    render_markdown,
    render_terminal,
    results_document,
    write_outputs,
)
from tacocc_eval.runs import Inventory, PredictionRun
from tacocc_eval.tables import build_tables, kfreq_table, per_class_table, ranges_table, summary_table


def _confusion(tp_car: int, fn_car: int, fp_car: int, free: int = 100) -> np.ndarray:
    cm = np.zeros((17, 17), dtype=np.int64)
    cm[4, 4], cm[4, 0], cm[0, 4], cm[0, 0] = tp_car, fn_car, fp_car, free
    cm[11, 11] = 10  # road, all right
    return cm


def _result(name: str, cm_25: np.ndarray, cm_all: np.ndarray, kfreq=None, eff=None, missing=()) -> RunResult:
    kfreq = kfreq or {b: KHist() for b in ("all", "small", "large", "tie")}
    return RunResult(
        run=PredictionRun(name, Path("/preds") / name),
        range_names=("25m", "all"),
        confusion=np.stack([cm_25, cm_all]),
        samples_scored=3,
        inventory=Inventory(frozenset({"a", "b", "c"}), tuple(missing), ()),
        missing_policy="skip",
        kfreq=kfreq,
        samples_with_k=sum(h.groups for b, h in kfreq.items() if b == "all"),
        efficiency=eff,
    )


@pytest.fixture
def results():
    k = {"all": KHist({1: 30, 2: 10}, 2), "small": KHist({1: 30}, 1), "large": KHist({2: 10}, 1), "tie": KHist()}
    eff = EfficiencySummary(3, 640.0, 600.0, 900.0, 3, 2048.0)
    a = _result("base", _confusion(3, 1, 0), _confusion(6, 2, 4), k, eff)
    b = _result("ours", _confusion(4, 0, 0), _confusion(9, 1, 2), missing=("d",))
    return [a, b]


def test_per_class_columns_and_values(results):
    t = per_class_table(results, compare_published=True)
    assert t.columns[4:] == published_tables()["nuscenes_val"]["classes"] == list(SEMANTIC_CLASSES)
    base = t.rows[0]
    # car: 6 / (6 + 2 + 4) = 50 %; road 100 %; geometry: occupied TP 16, union 16 + 2 + 4 = 22
    assert base[t.columns.index("car")] == pytest.approx(50.0)
    assert base[t.columns.index("driveable_surface")] == pytest.approx(100.0)
    assert base[t.columns.index("IoU")] == pytest.approx(100 * 16 / 22)
    assert base[t.columns.index("mIoU")] == pytest.approx(75.0)  # two classes with an IoU
    assert any("14 classes" in n for n in t.notes)
    paper = [r for r in t.rows if r[1] == "paper"]
    assert len(paper) == 12 and paper[-1][:4] == ["TACOcc(Ours)", "paper", 41.8, 28.4]


def test_summary_deltas(results):
    t = summary_table(results)
    assert t.columns == ["run", "samples", "missing", "IoU", "mIoU", "dIoU", "dmIoU"]
    assert t.rows[0][5] == 0.0 and t.rows[1][2] == 1
    assert t.rows[1][5] == pytest.approx(100 * (19 / 22 - 16 / 22))  # ours: 19 / (19 + 1 + 2)
    assert "left out" in t.notes[0]


def test_ranges_with_published_only_for_square(results):
    t = ranges_table(results, "square", compare_published=True)
    assert t.columns == ["method", "source", "IoU_25m", "mIoU_25m"]
    assert t.rows[0][2] == pytest.approx(100 * 13 / 14)  # 25 m: TP 3 + 10, union 13 + 1
    assert t.rows[-1] == ["TACOcc", "paper", 63.8, 41.8]
    assert all(r[1] == "ours" for r in ranges_table(results, "radial", compare_published=True).rows)


def test_kfreq_percentages(results):
    t = kfreq_table(results, "objects", "sample", compare_published=True)
    rows = {(r[0], r[2]): r for r in t.rows}
    all_row = rows[("base", "all")]
    assert all_row[3:5] == [2, 40] and all_row[t.columns.index("k=1 %")] == pytest.approx(75.0)
    assert ("ours", "all") not in rows  # that run recorded no k
    paper = rows[("TACOcc", "large")]
    assert paper[t.columns.index("k=1 %")] == pytest.approx(11.2, abs=0.05)  # the paper's text: k = 1 is 11.2 %
    assert "BEV connected components" in t.notes[0]


def test_render_formats(results, tmp_path):
    tables = build_tables(results, "square", "objects", "sample", compare_published=True)
    keys = [t.key for t in tables]
    assert keys == ["summary", "per_class", "ranges", "kfreq", "efficiency", "paper_components", "paper_k_range"]
    eff = tables[keys.index("efficiency")]
    assert eff.rows[0][3:7] == [0.64, 0.6, 0.9, 2.0]  # ms -> s, MiB -> GB

    text = render_terminal(tables[1])
    assert text.splitlines()[0] == tables[1].title and "TACOcc(Ours)" in text and "driveable_surface" in text
    md = render_markdown(tables)
    assert md.count("## ") == len(tables) and "| base | 3 | 0 | 72.7 | 75.0 | +0.0 | +0.0 |" in md

    parsed = list(csv.reader(io.StringIO(render_csv(tables[0]))))
    assert parsed[0] == tables[0].columns and float(parsed[2][3]) == pytest.approx(100 * 19 / 22, rel=1e-5)

    tex = render_latex(tables)
    assert tex.count(r"\begin{tabular}") == len(tables) and r"driveable\_surface" in tex and r"\toprule" in tex

    config = EvalConfig(nuscenes_occ_grid(), (25.0,))
    doc = results_document(results, config, "memory", tables)
    written = write_outputs(tmp_path, ["md", "csv", "json", "latex"], tables, doc)
    assert {p.name for p in written} >= {"tables.md", "tables.tex", "results.json", "per_class.csv"}
    back = json.loads((tmp_path / "results.json").read_text())
    run = back["runs"][1]
    cm = np.asarray(run["ranges"]["all"]["confusion"])
    car = run["ranges"]["all"]["per_class"]["car"]
    assert cm[4, 4] / (cm[4].sum() + cm[:, 4].sum() - cm[4, 4]) * 100 == pytest.approx(car)
    assert run["missing"] == ["d"] and run["ranges"]["all"]["per_class"]["bus"] is None  # NaN -> null
    assert back["tables"]["per_class"]["columns"][4] == "barrier"


def test_cells_and_escapes():
    assert format_cell(float("nan")) == "-" and format_cell(None) == "-" and format_cell(3) == "3"
    assert format_cell(2.345, ".2f") == "2.35" and format_cell(7.0, "d") == "7" and format_cell(1.0, "+.1f") == "+1.0"
    assert latex_escape("a_b 5% #1 & {x}") == r"a\_b 5\% \#1 \& \{x\}"
