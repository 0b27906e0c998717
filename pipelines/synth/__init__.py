"""The synthetic world: a procedural street, ray-cast lidar and shaded cameras, written in the exact
on-disk layout of nuScenes (``nuscenes/``) or SemanticKITTI (``semantickitti/``) with hidden ground truth
for checking prep. The modules here are shared by both layouts: the world and its meshes, ray casting
and shading, the lidar effects, the sky, visibility tracing, the scene pool, the config and the CLI."""
