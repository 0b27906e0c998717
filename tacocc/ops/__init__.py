"""Small pure-PyTorch operators on voxel grids, device-agnostic (CPU and CUDA).

One concept per module: ``voxel_hash`` (voxel -> row lookup), ``knn`` (exact kNN between voxel sets),
``sparse_conv`` (submanifold and strided sparse 3D convolution). Import what you need from the module;
this package imports nothing on its own.
"""
