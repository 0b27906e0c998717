"""The nuScenes sensor rig: LIDAR_TOP (a 32-beam HDL-32E) and six surround cameras.

Ego frame: x forward, y left, z up. LIDAR_TOP sits at about (0.94, 0, 1.84) m, rotated -90 degrees about
z so that the sensor's x points right and y forward. Cameras look along their z axis with x right and
y down; the six yaws and positions follow the nuScenes vehicles, CAM_BACK has the shorter lens.
"""

from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as np

from tacocc.geometry import make_transform, matrix_to_quaternion

from ..render import Camera
from .records import SensorCalibration

LIDAR_CHANNEL = "LIDAR_TOP"
CAMERA_CHANNELS: Tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)

# (x, y, z) on the ego in metres, yaw of the optical axis in degrees (0 = forward, + = left), fx at 1600 px.
_CAMERAS = {
    "CAM_FRONT": ((1.70, 0.00, 1.51), 0.0, 1266.4),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), -55.0, 1260.8),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 1272.6),
    "CAM_BACK": ((0.03, 0.00, 1.57), 180.0, 809.2),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 1256.7),
    "CAM_BACK_RIGHT": ((1.03, -0.48, 1.57), -110.0, 1259.5),
}
NUSCENES_IMAGE_SIZE = (1600, 900)  # width, height

# HDL-32E: 32 beams from -30.67 to +10.67 degrees; nuScenes sweeps carry ~34,720 points at 20 Hz.
HDL32_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
HDL32_AZIMUTH_STEPS = 1085
LIDAR_MAX_RANGE = 70.0
LIDAR_POSITION = (0.943713, 0.0, 1.84023)

# The ego body (for the lidar's own returns and their removal): a box in the ego frame.
EGO_BOX_MIN = (-1.0, -0.95, 0.0)
EGO_BOX_MAX = (3.8, 0.95, 1.75)


def lidar_to_ego() -> np.ndarray:
    R = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # sensor x -> ego -y, sensor y -> ego x
    return make_transform(R, LIDAR_POSITION)


def camera_rotation(yaw_deg: float) -> np.ndarray:
    """Camera -> ego rotation for an optical axis at ``yaw_deg`` (columns: x right, y down, z forward)."""
    y = np.deg2rad(yaw_deg)
    forward = np.array([np.cos(y), np.sin(y), 0.0])
    right = np.array([np.sin(y), -np.cos(y), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    return np.stack([right, down, forward], axis=1)


def make_cameras(width: int, height: int) -> List[Camera]:
    """The six cameras at an image size; intrinsics scale with the width (principal point centred)."""
    if width < 16 or height < 16:
        raise ValueError(f"--image-size must be at least 16x16, got {width}x{height}")
    s = width / NUSCENES_IMAGE_SIZE[0]
    cams = []
    for ch in CAMERA_CHANNELS:
        pos, yaw, fx = _CAMERAS[ch]
        K = np.array([[fx * s, 0.0, width / 2.0], [0.0, fx * s, height / 2.0], [0.0, 0.0, 1.0]])
        cams.append(Camera(ch, make_transform(camera_rotation(yaw), pos), K, width, height))
    return cams


def lidar_ray_directions() -> Tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the LIDAR_TOP frame (N, 3) and the ring (beam) index of each (N,)."""
    el = np.deg2rad(HDL32_ELEVATIONS_DEG)
    az = np.linspace(0.0, 2 * np.pi, HDL32_AZIMUTH_STEPS, endpoint=False)
    el_g, az_g = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g), np.sin(el_g)], axis=-1)
    ring = np.broadcast_to(np.arange(32)[:, None], el_g.shape)
    return d.reshape(-1, 3), ring.reshape(-1).astype(np.float32)


def calibrations(cameras: List[Camera]) -> List[SensorCalibration]:
    """The rig as nuScenes ``calibrated_sensor`` records."""
    T = lidar_to_ego()
    out = [SensorCalibration(LIDAR_CHANNEL, "lidar", tuple(T[:3, 3]), tuple(matrix_to_quaternion(T[:3, :3])))]
    for cam in cameras:
        out.append(
            SensorCalibration(
                cam.channel,
                "camera",
                tuple(float(v) for v in cam.sensor_to_ego[:3, 3]),
                tuple(float(v) for v in matrix_to_quaternion(cam.sensor_to_ego[:3, :3])),
                cam.intrinsic.tolist(),
            )
        )
    return out


def camera_by_channel(cameras: List[Camera]) -> Dict[str, Camera]:
    return {c.channel: c for c in cameras}
