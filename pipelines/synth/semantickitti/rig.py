"""The KITTI sensor rig: an HDL-64E velodyne, the left colour camera (image_2) and calib.txt.

Frames (all right-handed):

- ego: on the road under the velodyne, x forward, y left, z up (the world's `EgoPath.pose` frame);
- velodyne: the ego frame raised by 1.73 m (KITTI's mounting height), no rotation;
- camera 0 (rectified, grey, left): x right, y down, z forward; ``Tr`` maps velodyne -> camera 0, a
  rotation close to [[0, -1, 0], [0, 0, -1], [1, 0, 0]] with KITTI's small offsets (camera 0 sits
  0.27 m ahead of and 0.08 m below the velodyne);
- camera 2 (colour, left, image_2): camera 0 shifted by ``t2``, ``P2 = K [I | t2]``.

The numbers are KITTI's (the 2011_09_26 velodyne-to-camera calibration and the P2 of odometry sequences
00-02), with the intrinsics scaled by the image width and the principal point at the image centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Tuple

import numpy as np

from tacocc.geometry import invert_transform, make_transform

from ..render import Camera
from .config import KITTI_IMAGE_SIZE

VELODYNE_HEIGHT = 1.73  # metres above the road
LIDAR_MAX_RANGE = 120.0  # HDL-64E
LIDAR_MIN_RANGE = 1.0
# HDL-64E: an upper block of 32 lasers at 1/3 degree spacing from +2.0 degrees and a lower block of 32 at
# about 1/2 degree down to -24.8 degrees (the datasheet's 26.8 degree vertical field of view).
HDL64_ELEVATIONS_DEG = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])

KITTI_FOCAL = 718.856  # fx = fy of P2 at 1241 px (odometry sequences 00-02)
# Camera 2's offset in rectified camera-0 coordinates: K^-1 @ P2[:, 3] with KITTI's K and
# P2[:, 3] = (45.38225, -0.1130887, 0.003779761); camera 2 sits 6 cm left of camera 0.
CAMERA2_OFFSET = (0.05993858, -0.00113119, 0.003779761)
CAMERA1_OFFSET = (-0.53716572, 0.0, 0.0)  # the grey right camera, 0.54 m baseline (P1[0, 3] = -386.1448)
CAMERA3_OFFSET = (-0.47335236, 0.00202917, 0.004915215)  # the colour right camera (P3 of sequence 00)
# Velodyne -> unrectified camera 0 of the 2011_09_26 recordings (KITTI raw calib_velo_to_cam.txt).
_TR_ROTATION = np.array(
    [
        [7.533745e-03, -9.999714e-01, -6.166020e-04],
        [1.480249e-02, 7.280733e-04, -9.998902e-01],
        [9.998621e-01, 7.523790e-03, 1.480755e-02],
    ]
)
_TR_TRANSLATION = (-4.069766e-03, -7.631618e-02, -2.717806e-01)


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """The nearest rotation (KITTI's printed digits are orthonormal to ~1e-6 only), so that the inverse
    of Tr is exactly its transpose and poses round-trip through calib.txt without drift."""
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def velodyne_to_camera0() -> np.ndarray:
    """``Tr`` (4, 4): velodyne -> rectified camera 0."""
    return make_transform(_orthonormal(_TR_ROTATION), _TR_TRANSLATION)


def velodyne_to_ego() -> np.ndarray:
    """(4, 4): velodyne -> ego (the road point under the sensor)."""
    return make_transform(np.eye(3), (0.0, 0.0, VELODYNE_HEIGHT))


def intrinsics(width: int, height: int) -> np.ndarray:
    """(3, 3) K of the rectified cameras at an image size: KITTI's focal length scaled by the width."""
    f = KITTI_FOCAL * width / KITTI_IMAGE_SIZE[0]
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def projections(width: int, height: int) -> Dict[str, np.ndarray]:
    """{"P0".."P3": (3, 4)}: ``Pi = K [I | t_i]`` in rectified camera-0 coordinates."""
    K = intrinsics(width, height)
    out = {}
    for name, t in (("P0", (0.0, 0.0, 0.0)), ("P1", CAMERA1_OFFSET), ("P2", CAMERA2_OFFSET), ("P3", CAMERA3_OFFSET)):
        out[name] = K @ np.hstack([np.eye(3), np.asarray(t, float)[:, None]])
    return out


def velodyne_to_camera2() -> np.ndarray:
    """(4, 4): velodyne -> camera 2 = [I | t2] @ Tr (what `tacocc.semantickitti.velodyne_to_camera2` reads)."""
    shift = make_transform(np.eye(3), CAMERA2_OFFSET)
    return shift @ velodyne_to_camera0()


def camera2(width: int, height: int) -> Camera:
    """image_2 as a `Camera` (sensor -> ego, K) for the shared renderer."""
    cam_to_ego = velodyne_to_ego() @ invert_transform(velodyne_to_camera2())
    return Camera("image_2", cam_to_ego, intrinsics(width, height), width, height)


def calib_matrices(width: int, height: int) -> Tuple[Dict[str, np.ndarray], np.ndarray]:
    """(P0..P3, Tr) for `tacocc.semantickitti.format_calib`."""
    return projections(width, height), velodyne_to_camera0()


def hdl64_ray_directions(azimuth_step_deg: float) -> Tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the velodyne frame (N, 3), ring-major, and the ring (laser) index (N,).

    The columns start straight ahead and turn left (counter-clockwise seen from above), as the
    HDL-64E spins; N = 64 * round(360 / azimuth_step_deg).
    """
    steps = int(round(360.0 / azimuth_step_deg))
    el = np.deg2rad(HDL64_ELEVATIONS_DEG)
    az = np.linspace(0.0, 2 * np.pi, steps, endpoint=False)
    el_g, az_g = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g), np.sin(el_g)], axis=-1)
    ring = np.broadcast_to(np.arange(64)[:, None], el_g.shape)
    return d.reshape(-1, 3), ring.reshape(-1).astype(np.int64)


@dataclass(frozen=True)
class KittiPoses:
    """Poses of one sequence, from the world's ego path. All (4, 4)."""

    ego_to_world: Callable[[float], np.ndarray]  # t -> (4, 4), the world's EgoPath.pose

    def velodyne_to_world(self, t: float) -> np.ndarray:
        return self.ego_to_world(t) @ velodyne_to_ego()

    def camera0_to_world(self, t: float) -> np.ndarray:
        return self.velodyne_to_world(t) @ invert_transform(velodyne_to_camera0())

    def camera0_pose(self, t: float, t0: float = 0.0) -> np.ndarray:
        """poses.txt's entry: camera 0 at t in the camera-0 frame at t0 (the sequence's first scan)."""
        return invert_transform(self.camera0_to_world(t0)) @ self.camera0_to_world(t)
