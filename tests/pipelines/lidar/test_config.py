"""tacocc_prep.lidar.config: LidarConfig's checks, and the neighbourhood it derives from the sensor."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc_prep.lidar import (
    NUSCENES_EGO_BOX_MAX,
    NUSCENES_EGO_BOX_MIN,
    LidarConfig,
)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="outlier_search must be one of spherical, open3d"):
        LidarConfig(outlier_search="kdtree")
    with pytest.raises(ValueError, match="ego_box_min"):
        LidarConfig(ego_box_min=NUSCENES_EGO_BOX_MAX, ego_box_max=NUSCENES_EGO_BOX_MIN)


# --- the sensor's neighbourhood and mirror ghosts ----------------------------------------------------
def test_neighbourhood_from_the_sensor_and_the_sweeps():
    """r(d) / d is 1.5 beam steps or 0.035, the larger: the HDL-32E's 41.34 / 31 = 1.334 degrees give
    1.5 x 0.02328 = 0.0349, so 0.035; the HDL-64E's 26.8 / 63 = 0.425 degrees give 0.0111, so 0.035
    too (rough ground and leaves spread returns more than its beams are apart); a coarser 16-beam sensor
    (2 degrees apart) gives 0.0524. The neighbour count: 1 for one sweep, one more per 3 sweeps added."""
    from tacocc_prep.lidar.sensor import LidarSensor, hdl32e, hdl64e

    assert abs(hdl32e().beam_step_rad - np.deg2rad(41.34 / 31)) < 1e-12
    assert LidarConfig(sensor=hdl32e()).outlier_slope == 0.035
    assert LidarConfig(sensor=hdl64e(), point_columns=4).outlier_slope == 0.035
    vlp16 = LidarSensor("VLP-16", 16, 15.0, -15.0, 0.2, 255.0, True)
    assert abs(LidarConfig(sensor=vlp16).outlier_slope - 1.5 * np.deg2rad(2.0)) < 1e-12
    assert LidarConfig(outlier_radius_per_m=0.018).outlier_slope == 0.018
    assert [LidarConfig(nsweeps=n).outlier_neighbors for n in (1, 2, 3, 4, 7, 10)] == [1, 1, 1, 2, 3, 4]
    assert LidarConfig(nsweeps=10, outlier_min_neighbors=0).outlier_neighbors == 0
