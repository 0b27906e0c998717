"""The synthetic world: a procedural street, a spinning lidar and six cameras, written in the exact
nuScenes on-disk layout with SurroundOcc-style labels and hidden ground truth for checking prep."""
