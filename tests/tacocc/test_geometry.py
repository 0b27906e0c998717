"""Geometry: quaternions as nuScenes writes them (w, x, y, z), rigid transforms, projection."""

from __future__ import annotations

import numpy as np

from tacocc.geometry import (
    invert_transform,
    lidar_to_image_matrix,
    make_transform,
    matrix_to_quaternion,
    project_to_image,
    quaternion_to_matrix,
    quaternion_yaw,
    scale_intrinsics,
    transform_points,
    yaw_to_quaternion,
)


def test_quaternion_of_a_quarter_turn_about_z():
    q = (np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4))
    assert np.allclose(quaternion_to_matrix(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.isclose(quaternion_yaw(q), np.pi / 2)
    assert np.allclose(yaw_to_quaternion(np.pi / 2), q)


def test_matrix_quaternion_round_trip_on_random_rotations():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        assert np.allclose(matrix_to_quaternion(quaternion_to_matrix(q)), q, atol=1e-9)


def test_the_nuscenes_lidar_top_quaternion_points_x_right():
    # the real LIDAR_TOP calibration rotation of nuScenes (about -90 degrees about z)
    R = quaternion_to_matrix([0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817])
    assert np.allclose(R @ [0, 1, 0], [1, 0, 0], atol=0.03)  # sensor y (forward) -> ego x


def test_transforms_invert_and_keep_extra_columns():
    T = make_transform(yaw_to_quaternion(0.3), [1.0, -2.0, 0.5])
    pts = np.array([[1.0, 2.0, 3.0, 42.0]], np.float32)
    back = transform_points(invert_transform(T), transform_points(T, pts))
    assert np.allclose(back, pts, atol=1e-5) and back[0, 3] == 42.0 and back.dtype == np.float32


def test_projection_by_hand():
    K = np.array([[100.0, 0, 50], [0, 100, 25], [0, 0, 1]])
    uv, d = project_to_image(np.array([[1.0, -0.5, 10.0], [0, 0, -1.0]]), K)
    assert np.allclose(uv[0], [60.0, 20.0]) and d[0] == 10.0 and np.isnan(uv[1]).all()
    M = lidar_to_image_matrix(K, np.eye(4))
    p = M @ [1.0, -0.5, 10.0, 1.0]
    assert np.allclose(p[:2] / p[2], [60.0, 20.0])
    K2 = scale_intrinsics(K, 0.5, 0.5, 0, 4)
    assert np.allclose(K2, [[50, 0, 25], [0, 50, 8.5], [0, 0, 1]])
