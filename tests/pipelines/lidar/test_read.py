"""tacocc_prep.lidar.read: reading `.pcd.bin` and KITTI `.bin` files, and the checks the devkit skips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tacocc.errors import DataError
from tacocc_prep.lidar import (
    read_pcd_bin,
)


# --- reading --------------------------------------------------------------------------------------
def test_read_pcd_bin_round_trip(tmp_path):
    pts = np.arange(35, dtype=np.float32).reshape(7, 5)
    (tmp_path / "a.pcd.bin").write_bytes(pts.astype("<f4").tobytes())
    out = read_pcd_bin(tmp_path / "a.pcd.bin")
    assert out.dtype == np.float32 and out.shape == (7, 5)
    np.testing.assert_array_equal(out, pts)


def _sensor_file(tmp_path, rows) -> Path:
    path = tmp_path / "n015__LIDAR_TOP__1533151603547590.pcd.bin"
    path.write_bytes(np.asarray(rows, dtype="<f4").tobytes())
    return path


def test_read_pcd_bin_checks_the_sensors_columns(tmp_path):
    """With the sensor named, a file is refused, naming it and the sample, when its ring column is no
    beam index or its intensity is out of range: a 4-column file of a size that divides by 20 bytes
    reads as 5 shifted columns and fails so, where the devkit reads it without a word."""
    from tacocc_prep.lidar.sensor import hdl32e, hdl64e

    good = [[1.5, -2.0, 0.3, 17.0, 0.0], [10.0, 4.0, -1.2, 255.0, 31.0]]
    np.testing.assert_array_equal(read_pcd_bin(_sensor_file(tmp_path, good), sensor=hdl32e()), np.float32(good))
    four = np.array([[1.5, -2.0, 0.3, 17.0]] * 5, np.float32)  # 80 bytes: reads as 4 rows of 5
    cases = [
        ([[1.5, -2.0, 0.3, 17.0, 3.5]], "column 5 (ring) holds 3.5 at point 0, not a beam index 0..31"),
        ([[1.5, -2.0, 0.3, 17.0, 3.0], [1.0, 1.0, 1.0, 1.0, 32.0]], "holds 32 at point 1"),
        ([[1.5, -2.0, 0.3, 256.0, 3.0]], "column 4 (intensity) holds 256 at point 0, outside HDL-32E's 0..255"),
        ([[1.5, -2.0, 0.3, -1.0, 3.0]], "holds -1 at point 0"),
        (four.reshape(-1, 5), "or not 5 columns"),
    ]
    for rows, words in cases:
        path = _sensor_file(tmp_path, rows)
        with pytest.raises(DataError) as err:
            read_pcd_bin(path, token="tok9", sensor=hdl32e())
        message = str(err.value)
        assert message.startswith(f"{path} (sample tok9): ") and words in message and "\n" not in message, message
    # KITTI's remission is 0..1 and its files have no ring column
    kitti = tmp_path / "000000.bin"
    kitti.write_bytes(np.array([[1.0, 2.0, 0.5, 0.4], [3.0, 1.0, 0.0, 1.0]], "<f4").tobytes())
    assert read_pcd_bin(kitti, columns=4, sensor=hdl64e()).shape == (2, 4)
    kitti.write_bytes(np.array([[1.0, 2.0, 0.5, 40.0]], "<f4").tobytes())  # an intensity in 0..255: not KITTI's
    with pytest.raises(DataError, match="outside HDL-64E's 0..1"):
        read_pcd_bin(kitti, columns=4, sensor=hdl64e())


@pytest.mark.parametrize(
    "content, words",
    [
        (None, "missing"),
        (b"", "empty"),
        (np.zeros(5 * 6, "<f4").tobytes()[:-3], "117 bytes, not a multiple of 20"),  # cut mid-point
        (np.zeros((3, 4), "<f4").tobytes(), "48 bytes, not a multiple of 20"),  # 4 columns: the devkit misreads it
    ],
)
def test_read_pcd_bin_rejects_bad_files_naming_file_and_token(tmp_path, content, words):
    path = tmp_path / "n015__LIDAR_TOP__1533151603547590.pcd.bin"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DataError) as err:
        read_pcd_bin(path, token="tok123")
    message = str(err.value)
    assert "\n" not in message and words in message
    assert message.startswith(f"{path} (sample tok123): ")
    assert err.value.path == str(path) and err.value.token == "tok123"
