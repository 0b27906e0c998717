"""tacocc: camera + lidar 3D semantic occupancy prediction (TACOcc).

The library part: class table, grids, geometry, the label and cache formats, operators, the model.
It imports neither ``pipelines`` (offline prep) nor ``eval`` (the evaluation suite), and it imports
without nuscenes-devkit or open3d.
"""

__version__ = "0.1.0"
