"""Offline prep (``tacocc-prep``): the synthetic world, the nuScenes reader, sky masks, lidar
denoising and the Parquet shard writer. Imports ``tacocc``; never imported by it."""
