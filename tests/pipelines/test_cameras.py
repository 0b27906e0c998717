"""tacocc_prep.cameras.resize_image: the same pixels whichever layout the image comes in."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tacocc_prep.cameras import resize_image


def _reference(rgb: np.ndarray, size, crop: str) -> np.ndarray:
    # the straightforward way: a contiguous RGB copy, resized, then cropped from the top
    dst_w, dst_h = size
    scaled_h = int(round(rgb.shape[0] * dst_w / rgb.shape[1]))
    out = cv2.resize(np.ascontiguousarray(rgb), (dst_w, scaled_h), interpolation=cv2.INTER_AREA)
    top = {"top": scaled_h - dst_h, "center": (scaled_h - dst_h) // 2, "bottom": 0}[crop]
    return out[top : top + dst_h]


@pytest.mark.parametrize("crop", ["top", "center", "bottom"])
def test_a_bgr_buffer_view_and_a_plain_rgb_array_resize_alike(crop):
    bgr = np.random.default_rng(0).integers(0, 256, (90, 160, 3), dtype=np.uint8)
    view = bgr[:, :, ::-1]  # what read_image returns
    plain = np.ascontiguousarray(view)
    expected = _reference(plain, (64, 32), crop)
    for rgb in (view, plain):
        out, geo = resize_image(rgb, (64, 32), crop)
        assert out.shape == (32, 64, 3) and np.array_equal(out, expected)
        assert geo.scale == 0.4 and geo.crop_top == {"top": 4, "center": 2, "bottom": 0}[crop]


def test_at_scale_one_the_image_is_only_cropped():
    bgr = np.random.default_rng(1).integers(0, 256, (10, 16, 3), dtype=np.uint8)
    out, geo = resize_image(bgr[:, :, ::-1], (16, 8), "top")
    assert geo.scale == 1.0 and geo.crop_top == 2
    assert np.array_equal(out, bgr[2:, :, ::-1]) and np.shares_memory(out, bgr)  # a view, no copy
