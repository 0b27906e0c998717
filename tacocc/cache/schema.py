"""The cache row: one keyframe per row, as a pyarrow schema with the meaning of every column.

Frames: points, voxels, labels and the camera matrices are all in the frame of the keyframe's labels
(nuScenes: LIDAR_TOP, SurroundOcc labels; SemanticKITTI: the velodyne, the SSC voxels; Occ3D: the ego
frame at the keyframe, so ``lidar_to_ego`` is the identity and the ``lidar_*`` matrices start from the
ego frame). Raw arrays are little-endian bytes with their shape in a sibling column. The
(N, C) point and voxel arrays are stored column by column (the bytes of their (C, N) transpose:
``tacocc.cache.codec.encode_columns``); the others row by row.
"""

from __future__ import annotations

import pyarrow as pa

# Bumped whenever a column changes meaning; readers refuse other versions.
# 2: label sets (nuScenes, SemanticKITTI), unlabelled rows; 3: point and voxel arrays column by column;
# 4: Occ3D visibility masks; 5: the voxels on the preset's lidar input grid with the lidar branch's features
CACHE_FORMAT_VERSION = 5

POINT_COLUMNS = ("x", "y", "z", "intensity", "time_lag")  # lidar point features, float32
# the voxel features stored: the mean of each point column, then the mean x, y, z minus the voxel centre
# (the count, the lidar branch's last feature column, is ``voxel_counts``)
VOXEL_FEATURE_COLUMNS = tuple(f"mean_{c}" for c in POINT_COLUMNS) + ("offset_x", "offset_y", "offset_z")

SCHEMA = pa.schema(
    [
        pa.field("sample_token", pa.string(), nullable=False),
        pa.field("scene_token", pa.string(), nullable=False),
        pa.field("scene_name", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field(
            "labelset", pa.string(), nullable=False
        ),  # "nuscenes", "occ3d" or "semantickitti" (tacocc/labelsets.py)
        pa.field("timestamp", pa.int64(), nullable=False),  # microseconds (LIDAR_TOP keyframe)
        # lidar: denoised multi-sweep points (N, 5) float32 x y z intensity time_lag[s], column by column
        pa.field("points", pa.binary(), nullable=False),
        pa.field("num_points", pa.int32(), nullable=False),
        # lidar voxels on the grid the preset's lidar branch takes (the manifest's config: voxel_range,
        # voxel_size, max_points_per_voxel; null: every point), sorted by (x, y, z): (V, 3) uint16 x y z
        # indices, (V,) int32 point counts, (V, 8) float32 VOXEL_FEATURE_COLUMNS; coords and features column
        # by column. With the counts as a ninth column they are tacocc.ops.voxelize.dynamic_voxelize's
        # features of the points, bit for bit.
        pa.field("voxel_coords", pa.binary(), nullable=False),
        pa.field("voxel_counts", pa.binary(), nullable=False),
        pa.field("voxel_features", pa.binary(), nullable=False),
        pa.field("num_voxels", pa.int32(), nullable=False),
        # cameras, in CAMERA_CHANNELS order: resized / cropped JPEGs and sky masks (PNG)
        pa.field("camera_names", pa.list_(pa.string()), nullable=False),
        pa.field("images", pa.list_(pa.binary()), nullable=False),
        pa.field("sky_masks", pa.list_(pa.binary()), nullable=False),
        pa.field("image_size", pa.list_(pa.int32(), 2), nullable=False),  # height, width
        pa.field("intrinsics", pa.binary(), nullable=False),  # (6, 3, 3) float32, for the resized images
        pa.field("lidar_to_camera", pa.binary(), nullable=False),  # (6, 4, 4) float32
        pa.field("lidar_to_image", pa.binary(), nullable=False),  # (6, 4, 4) float32: [K 0; 0 1] @ lidar_to_camera
        pa.field("lidar_to_ego", pa.binary(), nullable=False),  # (4, 4) float32
        pa.field("ego_to_global", pa.binary(), nullable=False),  # (4, 4) float64 at the keyframe
        # labels: sparse rows (M, 4) uint16 x y z class, class 255 = ignore; every voxel not listed is free.
        # has_labels is false for a test split without labels (then labels holds no rows).
        pa.field("has_labels", pa.bool_(), nullable=False),
        pa.field("labels", pa.binary(), nullable=False),
        pa.field("num_labels", pa.int32(), nullable=False),
        pa.field("label_shape", pa.list_(pa.int32(), 3), nullable=False),
        pa.field("label_counts", pa.list_(pa.int64()), nullable=False),  # voxels of class 0..C-1, then ignore
        # Occ3D visibility masks on the label grid, bit-packed (tacocc.cache.codec.encode_voxel_mask); empty
        # bytes for label sets without them
        pa.field("mask_lidar", pa.binary(), nullable=False),
        pa.field("mask_camera", pa.binary(), nullable=False),
        # tags for the evaluation's k-frequency split (paper Tab. 5-6)
        pa.field("small_target_objects", pa.int32(), nullable=False),
        pa.field("large_target_objects", pa.int32(), nullable=False),
        pa.field("target_scene", pa.string(), nullable=False),  # "small", "large" or "tie" (tacocc/targets.py)
    ],
    metadata={"tacocc_cache_format": str(CACHE_FORMAT_VERSION)},
)

COLUMNS = tuple(SCHEMA.names)
