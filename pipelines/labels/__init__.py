"""`tacocc-prep labels`: dense occupancy labels from lidar, lidarseg and boxes (SurroundOcc's recipe on CPUs)."""
