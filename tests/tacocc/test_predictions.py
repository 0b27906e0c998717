"""The prediction file format: round trip, atomic writes, and a one-line error naming the file for
every kind of bad input."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc.errors import DataError
from tacocc.grid import GridSpec, nuscenes_occ_grid
from tacocc.predictions import k_histogram, prediction_path, read_prediction, write_prediction

GRID = GridSpec((0.0, 0.0, 0.0, 4.0, 3.0, 2.0), (1.0, 1.0, 1.0))  # 4 x 3 x 2


def _labels() -> np.ndarray:
    return (np.arange(24, dtype=np.uint8) % 17).reshape(4, 3, 2)


def _raw(path, **arrays):
    arrays.setdefault("format_version", np.int64(1))
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def test_round_trip_with_everything(tmp_path):
    path = write_prediction(
        tmp_path / "run", "tok-1", _labels(), {4: 7, 1: 3, 2: 0}, latency_ms=12.5, peak_mem_mb=2048, num_classes=17
    )
    assert path == tmp_path / "run" / "tok-1.npz"
    assert sorted(p.name for p in path.parent.iterdir()) == ["tok-1.npz"]  # no temporary left behind
    pred = read_prediction(path, GRID, 17)
    assert pred.token == "tok-1"
    np.testing.assert_array_equal(pred.labels, _labels())
    assert pred.labels.dtype == np.uint8
    assert pred.k_values.tolist() == [1, 4] and pred.k_counts.tolist() == [3, 7]  # sorted, zero count dropped
    assert pred.latency_ms == 12.5 and pred.peak_memory_mb == 2048.0


def test_optional_fields_absent(tmp_path):
    pred = read_prediction(write_prediction(tmp_path, "t", _labels(), num_classes=17), GRID, 17)
    assert pred.k_values is None and pred.k_counts is None and pred.latency_ms is None and pred.peak_memory_mb is None


def test_k_histogram_from_per_query_values():
    values, counts = k_histogram(np.array([3, 1, 1, 4, 3, 3]))
    assert values.tolist() == [1, 3, 4] and counts.tolist() == [2, 3, 1]
    values, counts = k_histogram(np.array([], dtype=np.int64))
    assert values.size == 0 and counts.size == 0


def test_writer_accepts_int64_labels_and_stores_uint8(tmp_path):
    pred = read_prediction(write_prediction(tmp_path, "t", _labels().astype(np.int64), num_classes=17), GRID, 17)
    assert pred.labels.dtype == np.uint8


@pytest.mark.parametrize(
    "labels, message",
    [
        (np.full((4, 3, 2), 17, dtype=np.uint8), "0..16"),
        (np.full((4, 3, 2), 255, dtype=np.uint8), "0..16"),
        (np.zeros((4, 3, 2), dtype=np.float32), "integers"),
        (np.zeros((4, 6), dtype=np.uint8), "3-D"),
    ],
)
def test_writer_rejects_bad_labels(tmp_path, labels, message):
    with pytest.raises(DataError, match=message) as info:
        write_prediction(tmp_path, "tok", labels, num_classes=17)
    assert str(tmp_path / "tok.npz") in str(info.value)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("token", ["../escape", "a/b", ".hidden", "", "sp ace"])
def test_tokens_that_cannot_be_file_names(tmp_path, token):
    with pytest.raises(DataError, match="token"):
        prediction_path(tmp_path, token)


def test_writer_rejects_negative_latency(tmp_path):
    with pytest.raises(DataError, match="latency_ms"):
        write_prediction(tmp_path, "t", _labels(), latency_ms=-1.0, num_classes=17)


def test_reader_on_the_real_grid(tmp_path):
    grid = nuscenes_occ_grid()
    labels = np.zeros(grid.shape, dtype=np.uint8)
    labels[100, 100, 3] = 4
    pred = read_prediction(write_prediction(tmp_path, "t", labels, num_classes=17), grid, 17)
    assert pred.labels.shape == (200, 200, 16) and pred.labels[100, 100, 3] == 4 and pred.labels.sum() == 4


@pytest.mark.parametrize(
    "arrays, message",
    [
        ({"labels": np.zeros((4, 3, 2), dtype=np.int64)}, "uint8"),
        ({"labels": np.zeros((3, 4, 2), dtype=np.uint8)}, "shape"),
        ({"labels": np.full((4, 3, 2), 17, dtype=np.uint8)}, r"0\.\.16.*\[17\]"),
        ({"labels": np.full((4, 3, 2), 255, dtype=np.uint8)}, r"\[255\]"),
        ({"k_values": np.array([1])}, "missing array 'labels'"),
        ({"labels": np.zeros((4, 3, 2), np.uint8), "latency": np.float64(3)}, "unknown arrays"),
        ({"labels": np.zeros((4, 3, 2), np.uint8), "k_values": np.array([1, 2])}, "together"),
        (
            {"labels": np.zeros((4, 3, 2), np.uint8), "k_values": np.array([1, 1]), "k_counts": np.array([2, 3])},
            "unique",
        ),
        ({"labels": np.zeros((4, 3, 2), np.uint8), "k_values": np.array([1.0]), "k_counts": np.array([2])}, "integers"),
        ({"labels": np.zeros((4, 3, 2), np.uint8), "latency_ms": np.array([1.0, 2.0])}, "latency_ms"),
        ({"labels": np.zeros((4, 3, 2), np.uint8), "peak_memory_mb": np.float64(np.nan)}, "peak_memory_mb"),
        ({"labels": np.zeros((4, 3, 2), np.uint8), "format_version": np.int64(2)}, "format_version"),
    ],
)
def test_reader_rejects_bad_files(tmp_path, arrays, message):
    path = _raw(tmp_path / "bad.npz", **arrays)
    with pytest.raises(DataError, match=message) as info:
        read_prediction(path, GRID, 17)
    text = str(info.value)
    assert text.startswith(str(path)) and "\n" not in text


def test_reader_rejects_unreadable_and_absent_files(tmp_path):
    garbage = tmp_path / "junk.npz"
    garbage.write_bytes(b"not a zip file at all")
    with pytest.raises(DataError, match="cannot read") as info:
        read_prediction(garbage, GRID, 17)
    assert str(garbage) in str(info.value)
    with pytest.raises(DataError, match="not found"):
        read_prediction(tmp_path / "nothing.npz", GRID, 17)
