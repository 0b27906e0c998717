"""Camera inputs for the cache: images resized and cropped to the model's input size, intrinsics moved
to match, and the lidar -> camera -> image matrices (lidar at the keyframe, camera at its own timestamp,
through the global frame, so ego motion between the two is compensated)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Tuple

import numpy as np

from tacocc.errors import DataError
from tacocc.geometry import invert_transform, lidar_to_image_matrix, scale_intrinsics

from .nuscenes_reader import CameraRef, SweepRef

CROP_MODES = ("top", "center", "bottom")


@dataclass(frozen=True)
class ImageGeometry:
    """How an image of (src_w, src_h) becomes (dst_w, dst_h): scale to the target width, then crop rows."""

    scale: float
    crop_top: int

    @staticmethod
    def fit(src_w: int, src_h: int, dst_w: int, dst_h: int, crop: str) -> "ImageGeometry":
        scale = dst_w / src_w
        scaled_h = int(round(src_h * scale))
        if scaled_h < dst_h:
            raise ValueError(
                f"an image of {src_w}x{src_h} scaled to width {dst_w} is {scaled_h} rows, fewer than the {dst_h} asked for"
            )
        spare = scaled_h - dst_h
        # 'top' removes rows from the top (mostly sky), as LSS-style pipelines do
        top = {"top": spare, "center": spare // 2, "bottom": 0}[crop]
        return ImageGeometry(scale, top)


_REDUCED_FLAGS = {
    1: "IMREAD_COLOR",
    2: "IMREAD_REDUCED_COLOR_2",
    4: "IMREAD_REDUCED_COLOR_4",
    8: "IMREAD_REDUCED_COLOR_8",
}


def decode_factor(src_w: int, src_h: int, dst_w: int, dst_h: int) -> int:
    """The largest r in 1, 2, 4, 8 that divides the file's size and still leaves at least the target's
    width and height: the JPEG is then decoded at 1/r scale (libjpeg's scaled IDCT averages each r x r
    block, which is what an area resize does), several times faster than a full decode and resize."""
    for r in (8, 4, 2):
        if src_w % r == 0 and src_h % r == 0 and src_w // r >= dst_w and src_h // r >= dst_h:
            return r
    return 1


def read_image(path: str, token: str, reduce: int = 1) -> np.ndarray:
    """(H, W, 3) uint8 RGB (``reduce`` = r: the image at 1/r of its size); a missing or corrupt image is
    an error naming the file and sample."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise DataError(p, "image file not found", token)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise DataError(p, f"could not read the image file: {e.strerror or e}", token) from None
    # the bytes read here and decoded from memory: cv2.imread's own file reading costs about 10% more
    # of a reduced decode (0.4-0.5 ms of a 1600 x 900 JPEG; benchmarks/bench_prep.py, "cameras: decode")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), getattr(cv2, _REDUCED_FLAGS[reduce])) if data else None
    if img is None:
        raise DataError(p, "corrupt or unreadable image", token)
    return img[:, :, ::-1]


def resize_image(rgb: np.ndarray, size: Tuple[int, int], crop: str) -> Tuple[np.ndarray, ImageGeometry]:
    """Resize (area filter) to ``size`` = (width, height) with the crop policy; returns the image (a view,
    possibly not contiguous) and the geometry used.

    ``read_image`` gives a channel-reversed view of OpenCV's BGR buffer; resizing that buffer and
    reversing the result is the same per-channel arithmetic without copying the full-size image, and at
    scale 1 (the paper preset's 1600-wide input) the crop is only a view."""
    import cv2

    h, w = rgb.shape[:2]
    dst_w, dst_h = size
    geo = ImageGeometry.fit(w, h, dst_w, dst_h, crop)
    scaled_h = int(round(h * geo.scale))
    flipped = rgb[:, :, ::-1]
    reverse = flipped.flags.c_contiguous  # a view of a BGR buffer: work on the buffer
    source = flipped if reverse else np.ascontiguousarray(rgb)
    if (dst_w, scaled_h) == (w, h):
        resized = source
    else:
        resized = cv2.resize(
            source, (dst_w, scaled_h), interpolation=cv2.INTER_AREA if geo.scale < 1 else cv2.INTER_LINEAR
        )
    if reverse:
        resized = resized[:, :, ::-1]
    return resized[geo.crop_top : geo.crop_top + dst_h], geo


def camera_matrices(
    cam: CameraRef, keyframe: SweepRef, geo: ImageGeometry, src_size: Tuple[int, int]
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K' (3, 3) for the resized image, lidar -> camera (4, 4), lidar -> image (4, 4)).

    The intrinsics in the tables belong to the file's size; when the file on disk differs (a user's
    pre-resized copy), the intrinsics are scaled to the file first.
    """
    w, h = src_size
    resized_copy = cam.width > 0 and (w, h) != (cam.width, cam.height)
    K = scale_intrinsics(cam.intrinsic, w / cam.width, h / cam.height) if resized_copy else cam.intrinsic
    K2 = scale_intrinsics(K, geo.scale, geo.scale, 0.0, geo.crop_top)
    lidar_to_global = keyframe.ego_to_global @ keyframe.sensor_to_ego
    cam_to_global = cam.ego_to_global @ cam.sensor_to_ego
    lidar_to_cam = invert_transform(cam_to_global) @ lidar_to_global
    return K2, lidar_to_cam, lidar_to_image_matrix(K2, lidar_to_cam)
