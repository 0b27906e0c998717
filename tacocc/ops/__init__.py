"""Small pure-PyTorch operators on voxel grids, device-agnostic (CPU and CUDA).

One concept per module: ``voxel_hash`` (voxel -> row lookup), ``knn`` (exact kNN between voxel sets),
``sparse_conv`` (submanifold and strided sparse 3D convolution), ``voxelize`` (dynamic voxelization),
``lss`` (the LSS lift and voxel pooling), ``gaussians`` (3D Gaussians and their EWA projection),
``rasterize`` (tile-based Gaussian compositing), ``ssim`` (D-SSIM and the photometric loss), and the
optional CUDA backends ``spconv_backend`` and ``gsplat_backend``. Import what you need from the module;
this package imports nothing on its own.
"""
