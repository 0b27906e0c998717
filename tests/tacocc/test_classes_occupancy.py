"""The class table and the SurroundOcc label files."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc.classes import CLASS_NAMES, IGNORE, PALETTE, class_index, colorize
from tacocc.errors import DataError
from tacocc.grid import GridSpec
from tacocc.occupancy import dense_to_sparse, label_path, load_occupancy, save_occupancy, sparse_to_dense

GRID = GridSpec((0, 0, 0, 2, 2, 1), (0.5, 0.5, 0.5))  # 4 x 4 x 2


def test_class_table():
    assert len(CLASS_NAMES) == 17 and CLASS_NAMES[4] == "car" and CLASS_NAMES[16] == "vegetation"
    assert class_index("traffic_cone") == 8 and PALETTE[4] == (0, 150, 245)
    with pytest.raises(ValueError, match="unknown class 'cat'"):
        class_index("cat")
    rgb = colorize(np.array([[0, 4, 255, 300]]))
    assert (
        rgb[0, 1].tolist() == [0, 150, 245]
        and rgb[0, 2].tolist() == [0, 0, 0]
        and rgb[0, 0].tolist() == [255, 255, 255]
    )


def test_noise_becomes_ignore_and_the_rest_is_free():
    rows = np.array([[0, 0, 0, 4], [1, 2, 1, 0], [3, 3, 1, 16]], np.int64)
    dense = sparse_to_dense(rows, GRID)
    assert dense[0, 0, 0] == 4 and dense[1, 2, 1] == IGNORE and dense[3, 3, 1] == 16
    assert (dense == 0).sum() == 32 - 3


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int32, np.int64])
def test_any_integer_dtype_round_trips(tmp_path, dtype):
    dense = np.zeros(GRID.shape, np.uint8)
    dense[1, 1, 0], dense[2, 3, 1] = 7, IGNORE
    p = tmp_path / "x.npy"
    np.save(p, dense_to_sparse(dense).astype(dtype))
    assert np.array_equal(load_occupancy(p, GRID), dense)
    save_occupancy(tmp_path / "y.npy", dense)
    assert np.load(tmp_path / "y.npy").dtype == np.uint8


def test_bad_label_files_name_the_file(tmp_path):
    p = tmp_path / "bad.npy"
    np.save(p, np.zeros((3, 3), np.int64))
    with pytest.raises(DataError, match=r"bad.npy: label array must have shape \(N, 4\)"):
        load_occupancy(p, GRID)
    np.save(p, np.array([[4, 0, 0, 1]]))
    with pytest.raises(DataError, match="outside the grid"):
        load_occupancy(p, GRID)
    np.save(p, np.array([[0, 0, 0, 17]]))
    with pytest.raises(DataError, match="labels must be 0..16"):
        load_occupancy(p, GRID)
    np.save(p, np.zeros((1, 4), np.float32))
    with pytest.raises(DataError, match="must be integers"):
        load_occupancy(p, GRID)
    with pytest.raises(DataError, match="not found"):
        load_occupancy(tmp_path / "none.npy", GRID)


def test_label_path_layout():
    assert (
        str(label_path("/o", "samples/LIDAR_TOP/n015__LIDAR_TOP__1.pcd.bin"))
        == "/o/samples/n015__LIDAR_TOP__1.pcd.bin.npy"
    )
