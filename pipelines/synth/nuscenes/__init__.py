"""The synthetic world in the nuScenes layout: the rig (LIDAR_TOP and six cameras), the 13 tables and
their vocabulary, nuScenes-lidarseg, SurroundOcc-style and Occ3D labels, the writer, summary and figures."""
