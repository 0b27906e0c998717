"""tacocc_prep.lidar.screen: steps 1-5 of the denoiser (non-finite, too close, ego, below ground, out of
range), on both paths (the ``kernels`` fixture)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from lidar_testdata import CODE, FAR_EGO, LIDAR_TO_EGO, NO_OUTLIERS, cloud, ego_to_lidar, transform

from tacocc.geometry import make_transform
from tacocc.grid import GridSpec
from tacocc_prep.lidar import (
    NUSCENES_EGO_BOX_MAX,
    LidarConfig,
    denoise_points,
    voxelize,
)


# --- filtering ------------------------------------------------------------------------------------
@pytest.mark.usefixtures("kernels")
def test_ego_box_in_each_sweeps_own_ego_frame():
    z_roof = NUSCENES_EGO_BOX_MAX[2] - 0.05
    p_ego = [
        (-0.5, 0.0, z_roof),  # on the roof, 1.45 m behind the lidar: ego
        (3.85, 0.5, 1.0),  # bonnet, inside the 0.1 m margin: ego
        (3.95, 0.5, 1.0),  # 5 cm beyond the margin: kept
        (3.85, 0.98, 0.0),  # the ground beside the car: the box bottom is raised, kept
        (-0.5, 0.0, NUSCENES_EGO_BOX_MAX[2] + 0.15),  # above the roof beyond the margin: kept
        (3.88, -1.03, 0.12),  # the bonnet's low corner, the box's point farthest from the lidar: ego
        (3.88, -1.03, 0.08),  # 2 cm below it, under the raised bottom: kept
    ]
    res = denoise_points(cloud(ego_to_lidar(p_ego)), NO_OUTLIERS, lidar_to_ego=LIDAR_TO_EGO)
    np.testing.assert_array_equal(res.reason, [CODE["ego"], CODE["ego"], 0, 0, 0, CODE["ego"], 0])
    assert res.counts == {
        "non_finite": 0,
        "too_close": 0,
        "ego": 3,
        "below_ground": 0,
        "out_of_range": 0,
        "outlier": 0,
        "kept": 4,
    }

    # A roof return of a sweep taken 5 m earlier lies 5 m behind the keyframe's car (lidar y is forward):
    # it is the ego's when it comes from that sweep, and a real point when it comes from the keyframe.
    back = make_transform(np.eye(3), (0.0, -5.0, 0.0))  # that sweep's sensor frame -> the keyframe's
    roof_then = transform(back, ego_to_lidar((-0.5, 0.0, z_roof)))
    points = cloud(np.concatenate([roof_then, roof_then]))
    res = denoise_points(
        points,
        NO_OUTLIERS,
        lidar_to_ego=LIDAR_TO_EGO,
        sweep_to_keyframe=np.stack([np.eye(4), back]),
        source_file=np.array([1, 0]),
    )
    np.testing.assert_array_equal(res.reason, [CODE["ego"], 0])


@pytest.mark.usefixtures("kernels")
def test_non_finite_too_close_and_out_of_range_at_the_exact_boundary():
    below_50 = float(np.nextafter(np.float32(50.0), np.float32(0.0)))
    xyz = [
        (np.nan, 10.05, 0.05),
        (10.05, np.inf, 0.05),
        (0.0, 0.6, 0.0),  # 0.6 m from the sensor (min_range 1 m), off the ego box (0.94 m ahead of the lidar)
        (-50.0, 10.05, 0.05),
        (below_50, 10.05, 0.05),
        (50.0, 10.05, 0.05),  # lower bound in, upper bound out
        (10.05, -50.0, -5.0),
        (10.05, below_50, 0.05),
        (10.05, 50.0, 0.05),
        (10.05, 10.05, float(np.nextafter(np.float32(3.0), np.float32(0.0)))),
        (10.05, 10.05, 3.0),
        (10.05, 10.05, -5.01),
    ]
    # the last point, 3.2 m below the road at 14 m, is also a mirror ghost: the range's bounds are what is
    # tested here, so the ghost rule is set aside
    res = denoise_points(cloud(xyz), replace(NO_OUTLIERS, ghost_margin=100.0), lidar_to_ego=LIDAR_TO_EGO)
    nf, tc, oor = CODE["non_finite"], CODE["too_close"], CODE["out_of_range"]
    np.testing.assert_array_equal(res.reason, [nf, nf, tc, 0, 0, oor, 0, 0, oor, 0, oor, oor])
    np.testing.assert_array_equal(res.keep, res.reason == 0)
    # voxelize agrees on what is inside, and where the bounds fall
    vox = voxelize(cloud(xyz), GridSpec(LidarConfig().pc_range, (0.1, 0.1, 0.1)))
    assert len(vox.coords) == 6 and vox.counts.sum() == 6  # the too-close point is inside the grid
    assert {tuple(c) for c in vox.coords} == {
        (500, 506, 50),
        (0, 600, 50),
        (999, 600, 50),
        (600, 0, 0),
        (600, 999, 50),
        (600, 600, 79),
    }


@pytest.mark.usefixtures("kernels")
def test_too_close_is_measured_from_each_sweeps_own_moved_and_turned_sensor():
    # The sweep's sensor sat 6 m ahead of the keyframe's, turned 90 degrees: a point 0.5 m beside it is
    # too close for that sweep and fine for the keyframe; the same point from the keyframe is 6 m away.
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    sweep_to_key = make_transform(turn, (0.0, 6.0, 0.0))
    p_near_sweep = (0.5, 6.0, 0.0)
    p_near_key = (0.0, 0.7, 0.3)
    points = cloud([p_near_sweep, p_near_sweep, p_near_key, p_near_key])
    res = denoise_points(
        points,
        NO_OUTLIERS,
        lidar_to_ego=FAR_EGO,
        sweep_to_keyframe=np.stack([np.eye(4), sweep_to_key]),
        source_file=np.array([1, 0, 1, 0]),
    )
    np.testing.assert_array_equal(res.reason, [CODE["too_close"], 0, 0, CODE["too_close"]])
    # the same points file by file (the slice-per-file path), with a file between that holds no point
    by_file = denoise_points(
        points[[1, 3, 0, 2]],
        NO_OUTLIERS,
        lidar_to_ego=FAR_EGO,
        sweep_to_keyframe=np.stack([np.eye(4), np.eye(4), sweep_to_key]),
        source_file=np.array([0, 0, 2, 2]),
    )
    np.testing.assert_array_equal(by_file.reason, [0, CODE["too_close"], CODE["too_close"], 0])


@pytest.mark.usefixtures("kernels")
def test_mirror_ghosts_below_the_road_by_hand():
    """Below ``ground_z`` (0: the nuScenes ego frame's road) by more than 1 m + 0.1 rho: at rho = 10 m a
    point 1.9 m down is a ditch or a falling road (kept), 2.1 m down a ghost; at rho = 20 m, 2.9 m down
    is kept and 3.1 m down is not. KITTI's velodyne frame is its ego frame, its road at z = -1.73."""
    p_ego = [(10.0, 0.0, -1.9), (10.0, 0.0, -2.1), (20.0, 0.0, -2.9), (20.0, 0.0, -3.1), (10.0, 3.0, 0.2)]
    res = denoise_points(cloud(ego_to_lidar(p_ego)), NO_OUTLIERS, lidar_to_ego=LIDAR_TO_EGO)
    bg = CODE["below_ground"]
    np.testing.assert_array_equal(res.reason, [0, bg, 0, bg, 0])
    kitti = replace(NO_OUTLIERS, ground_z=-1.73)
    res = denoise_points(cloud([(20.0, 0.0, -1.73 - 2.9), (20.0, 0.0, -1.73 - 3.1)]), kitti, lidar_to_ego=np.eye(4))
    np.testing.assert_array_equal(res.reason, [0, bg])
