"""Cache cells: raw arrays with their shapes, JPEG and mask PNG round trips."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc.cache.codec import (
    decode_array,
    decode_columns,
    decode_jpeg,
    decode_mask,
    decode_voxel_mask,
    encode_array,
    encode_columns,
    encode_jpeg,
    encode_mask,
    encode_voxel_mask,
)


def test_array_round_trip_and_wrong_length():
    a = np.arange(12, dtype=np.float64).reshape(3, 4)
    b = encode_array(a, "<f4")
    assert len(b) == 48
    assert np.array_equal(decode_array(b, "<f4", (3, 4)), a.astype(np.float32))
    with pytest.raises(ValueError, match="48 bytes, expected 40"):
        decode_array(b, "<f4", (2, 5))


def test_columns_are_stored_column_by_column():
    a = np.array([[1, 2, 3], [4, 5, 6]], np.int32)  # two rows of three columns
    b = encode_columns(a, "<i4")
    assert b == np.array([1, 4, 2, 5, 3, 6], "<i4").tobytes()  # x of every row, then y, then z
    back = decode_columns(b, "<i4", (2, 3))
    assert np.array_equal(back, a) and back.flags.c_contiguous
    with pytest.raises(ValueError, match="24 bytes, expected 32"):
        decode_columns(b, "<i4", (2, 4))
    with pytest.raises(ValueError, match=r"\(N, C\)"):
        encode_columns(np.zeros(3), "<f4")


def test_mask_round_trip_is_exact():
    rng = np.random.default_rng(0)
    m = rng.random((37, 53)) < 0.3
    png = encode_mask(m)
    assert np.array_equal(decode_mask(png), m)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and png[12:16] == b"IHDR" and png[24] == 1  # bit depth 1
    assert np.array_equal(decode_mask(encode_mask(m[::2, ::-1])), m[::2, ::-1])  # a strided view too


def test_jpeg_round_trip_is_close_and_corrupt_bytes_fail():
    img = np.zeros((32, 48, 3), np.uint8)
    img[:, :24] = (200, 30, 30)  # red left half: checks the RGB order survives
    back = decode_jpeg(encode_jpeg(img, 95))
    assert back.shape == img.shape and np.abs(back.astype(int) - img).mean() < 4
    assert back[16, 5, 0] > 150 and back[16, 5, 2] < 80
    with pytest.raises(ValueError, match="corrupt JPEG"):
        decode_jpeg(b"\xff\xd8 nope")


def test_voxel_mask_round_trip_and_bit_order():
    mask = np.zeros((2, 3, 4), bool)
    mask[0, 0, 0] = mask[1, 2, 3] = True
    buf = encode_voxel_mask(mask)
    assert len(buf) == 3 and buf[0] == 0b1000_0000 and buf[-1] == 0b0000_0001  # C order, first voxel in the top bit
    assert np.array_equal(decode_voxel_mask(buf, (2, 3, 4)), mask)
    with pytest.raises(ValueError, match="expected 3 for a"):
        decode_voxel_mask(buf[:2], (2, 3, 4))
