"""Arrays <-> the bytes stored in cache cells: raw little-endian buffers, JPEG and PNG.

Raw buffers carry no shape: the schema stores the shape beside them (``*_shape`` columns) so a reader
never guesses, and a wrong length is an error, not a silent reshape.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def encode_array(arr: np.ndarray, dtype: str) -> bytes:
    """C-contiguous little-endian bytes of ``arr`` as ``dtype`` (e.g. ``"<f4"``)."""
    return np.ascontiguousarray(arr, dtype=np.dtype(dtype)).tobytes()


def decode_array(buf: bytes, dtype: str, shape: Sequence[int]) -> np.ndarray:
    """The inverse of `encode_array`; raises ValueError when the byte count does not fit the shape."""
    dt = np.dtype(dtype)
    expected = int(np.prod(shape)) * dt.itemsize
    if len(buf) != expected:
        raise ValueError(f"cache cell holds {len(buf)} bytes, expected {expected} for {tuple(shape)} {dt}")
    return np.frombuffer(buf, dtype=dt).reshape(tuple(shape))


def encode_columns(arr: np.ndarray, dtype: str) -> bytes:
    """(N, C) ``arr`` stored column by column: the bytes of the (C, N) transpose.

    Points and voxel features are rows of unlike quantities (coordinates, an intensity of a few hundred
    values, a time lag of ten); laid out column by column, each run of bytes is alike, and zstd packs
    them tighter and faster than row by row (measured on 8 synthetic keyframes' points: 3.16 instead of
    3.45 MB per keyframe, 18 instead of 26-40 ms).
    """
    a = np.asarray(arr)
    if a.ndim != 2:
        raise ValueError(f"encode_columns: expected an (N, C) array, got shape {a.shape}")
    return encode_array(a.T, dtype)


def decode_columns(buf: bytes, dtype: str, shape: Sequence[int]) -> np.ndarray:
    """The inverse of `encode_columns`: a C-contiguous (N, C) array of ``shape`` = (N, C)."""
    n, c = (int(v) for v in shape)
    return np.ascontiguousarray(decode_array(buf, dtype, (c, n)).T)


def encode_jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes."""
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("could not encode JPEG")
    return buf.tobytes()


def decode_jpeg(buf: bytes) -> np.ndarray:
    """JPEG bytes -> (H, W, 3) uint8 RGB; ValueError on a corrupt image."""
    import cv2

    img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("corrupt JPEG")
    return img[:, :, ::-1].copy()


def encode_mask(mask: np.ndarray) -> bytes:
    """(H, W) bool -> a 1-bit PNG (it decodes as a grey image of 0 / 255). One bit per pixel is a quarter
    of the bytes and an eighth of the zlib work of an 8-bit grey PNG: 2 instead of 16 ms at 1600 x 896."""
    import cv2

    grey = np.ascontiguousarray(mask, dtype=bool).view(np.uint8) * np.uint8(255)
    ok, buf = cv2.imencode(".png", grey, [cv2.IMWRITE_PNG_BILEVEL, 1, cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise ValueError("could not encode mask")
    return buf.tobytes()


def decode_mask(buf: bytes) -> np.ndarray:
    """Bytes from `encode_mask` -> (H, W) bool."""
    import cv2

    img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError("corrupt mask PNG")
    return img > 127


def encode_voxel_mask(mask: np.ndarray) -> bytes:
    """(X, Y, Z) bool voxels -> bytes, 8 voxels per byte in C order, the first in the top bit."""
    return np.packbits(np.ascontiguousarray(mask, dtype=bool).reshape(-1), bitorder="big").tobytes()


def decode_voxel_mask(buf: bytes, shape: Sequence[int]) -> np.ndarray:
    """The inverse of `encode_voxel_mask`; raises ValueError when the byte count does not fit the shape."""
    n = int(np.prod(shape))
    if len(buf) != (n + 7) // 8:
        raise ValueError(f"cache cell holds {len(buf)} bytes, expected {(n + 7) // 8} for a {tuple(shape)} voxel mask")
    return np.unpackbits(np.frombuffer(buf, np.uint8), count=n, bitorder="big").astype(bool).reshape(tuple(shape))
