"""tacocc_prep.cameras: read_image decodes what cv2.imread decodes (or names the file it cannot read);
resize_image gives the same pixels whichever layout the image comes in."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tacocc.errors import DataError
from tacocc_prep.cameras import read_image, resize_image


@pytest.mark.parametrize("reduce", [1, 2, 4, 8])
@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_read_image_gives_the_pixels_cv2_imread_gives(tmp_path, reduce, ext):
    # a smooth picture with detail, 160 x 96 (divisible by 8), written as JPEG and as PNG
    yy, xx = np.mgrid[0:96, 0:160]
    bgr = np.stack([xx * 1.5, yy * 2.5, (xx * yy) % 251], axis=-1).astype(np.uint8)
    path = tmp_path / f"cam{ext}"
    assert cv2.imwrite(str(path), bgr)
    flag = {
        1: cv2.IMREAD_COLOR,
        2: cv2.IMREAD_REDUCED_COLOR_2,
        4: cv2.IMREAD_REDUCED_COLOR_4,
        8: cv2.IMREAD_REDUCED_COLOR_8,
    }
    expected = cv2.imread(str(path), flag[reduce])[:, :, ::-1]
    out = read_image(str(path), "tok", reduce)
    assert out.shape == (96 // reduce, 160 // reduce, 3) and np.array_equal(out, expected)


@pytest.mark.parametrize(
    "content, message",
    [(b"", "corrupt or unreadable image"), (b"\xff\xd8\xff\xe0 not a jpeg", "corrupt or unreadable image")],
)
def test_read_image_names_the_file_it_cannot_decode(tmp_path, content, message):
    path = tmp_path / "bad.jpg"
    path.write_bytes(content)
    with pytest.raises(DataError, match=message) as err:
        read_image(str(path), "sample-7")
    assert "bad.jpg" in str(err.value) and "sample-7" in str(err.value)
    with pytest.raises(DataError, match="image file not found"):
        read_image(str(tmp_path / "absent.jpg"), "sample-7")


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
