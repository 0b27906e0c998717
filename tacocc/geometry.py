"""Rigid transforms, quaternions as nuScenes writes them (w, x, y, z), and pinhole projection.

All functions take and return numpy arrays; 4x4 matrices are homogeneous transforms that map points
from a source frame into a target frame (``p_target = T @ p_source``).
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np


def quaternion_to_matrix(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> (3, 3) rotation matrix. The quaternion is normalised first."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def yaw_to_quaternion(yaw: float) -> np.ndarray:
    """Rotation about +z by ``yaw`` radians -> (w, x, y, z)."""
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])


def quaternion_yaw(q: Sequence[float]) -> float:
    """Heading (rotation about +z) of a quaternion (w, x, y, z), in radians."""
    R = quaternion_to_matrix(q)
    return float(np.arctan2(R[1, 0], R[0, 0]))


def make_transform(rotation: np.ndarray, translation: Sequence[float]) -> np.ndarray:
    """Rotation (3x3 matrix or (w, x, y, z) quaternion) and translation -> (4, 4) transform."""
    rot = np.asarray(rotation, dtype=np.float64)
    if rot.shape == (4,):
        rot = quaternion_to_matrix(rot)
    if rot.shape != (3, 3):
        raise ValueError(f"rotation must be a 3x3 matrix or a (w, x, y, z) quaternion, got shape {rot.shape}")
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform, without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, >=3) points; extra columns (intensity, ...) pass through."""
    pts = np.asarray(points)
    out = pts.astype(np.float64, copy=True)
    out[:, :3] = pts[:, :3] @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
    return out.astype(pts.dtype) if np.issubdtype(pts.dtype, np.floating) else out


def pose_matrix(record: dict) -> np.ndarray:
    """A nuScenes ``ego_pose`` or ``calibrated_sensor`` record -> its (4, 4) transform
    (sensor -> ego for calibrated_sensor, ego -> global for ego_pose)."""
    return make_transform(np.asarray(record["rotation"]), record["translation"])


def project_to_image(points_cam: np.ndarray, K: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(N, 3) points in a camera frame (z forward) and (3, 3) intrinsics -> ((N, 2) pixels, (N,) depth).
    Pixels of points behind the camera (depth <= 0) are NaN."""
    pts = np.asarray(points_cam, dtype=np.float64)[:, :3]
    depth = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = pts @ np.asarray(K, dtype=np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    uv[depth <= 0] = np.nan
    return uv, depth


def lidar_to_image_matrix(K: np.ndarray, lidar_to_cam: np.ndarray) -> np.ndarray:
    """(3, 3) intrinsics and (4, 4) lidar->camera -> (4, 4) lidar->image ``[K 0; 0 1] @ lidar_to_cam``,
    so that ``(u*d, v*d, d, 1) = M @ (x, y, z, 1)``."""
    viewpad = np.eye(4)
    viewpad[:3, :3] = np.asarray(K, dtype=np.float64)
    return viewpad @ np.asarray(lidar_to_cam, dtype=np.float64)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float, crop_x: float = 0.0, crop_y: float = 0.0) -> np.ndarray:
    """Intrinsics after resizing an image by (sx, sy) and then cropping ``crop_x, crop_y`` pixels
    from the left and top of the resized image."""
    out = np.asarray(K, dtype=np.float64).copy()
    out[0, :] *= sx
    out[1, :] *= sy
    out[0, 2] -= crop_x
    out[1, 2] -= crop_y
    return out
