"""A shrunken tiny model and a short training config, shared by the training tests."""

from __future__ import annotations

from dataclasses import replace

from tacocc.model.config import TACOccConfig, tiny
from tacocc.model.fuser import FuserConfig
from tacocc.train.config import TrainConfig

# Three stages (z halved in two) keep the preset's lidar input grid under a smaller volume, so the lidar
# branch reads the cache's voxels as the preset's does.
ON_THE_PRESETS_GRID = dict(num_stages=3, z_stride_stages=2, channels=(8, 8, 16, 16), out_channels=16)


def micro(mode: str = "dynamic") -> TACOccConfig:
    """The tiny preset shrunk for tests: a 50 x 50 x 4 volume, 16 channels."""
    t = tiny()
    c = 16
    fuser = FuserConfig(channels=c, mode=mode, fixed_k=2)
    return replace(
        t,
        name="micro",
        image=replace(
            t.image,
            voxel_size=(2.0, 2.0, 2.0),
            context_channels=c,
            neck_channels=32,
            depth_net_channels=32,
            depth_step=2.0,
        ),
        lidar=replace(t.lidar, out_shape=(50, 50, 4), **ON_THE_PRESETS_GRID),
        fuser=fuser,
        head=replace(t.head, in_channels=fuser.out_channels, channels=16),
    )


FAST = TrainConfig(steps=6, lr=3e-3, warmup_steps=1, checkpoint_every=3, log_every=1, seed=0)


def micro_kitti() -> TACOccConfig:
    """The kitti preset shrunk for tests: a 32 x 32 x 4 volume (1.6 m voxels), 16 channels, cascade 8."""
    from tacocc.model.config import kitti

    k = kitti()
    c = 16
    fuser = FuserConfig(channels=c, mode="dynamic", k_candidates=(1, 2))
    return replace(
        k,
        name="micro-kitti",
        image=replace(
            k.image,
            voxel_size=(1.6, 1.6, 1.6),
            context_channels=c,
            neck_channels=32,
            depth_net_channels=32,
            depth_step=2.0,
        ),
        lidar=replace(k.lidar, out_shape=(32, 32, 4), **ON_THE_PRESETS_GRID),
        fuser=fuser,
        head=replace(k.head, in_channels=fuser.out_channels, channels=16, cascade_ratio=8),
    )


def micro_occ3d() -> TACOccConfig:
    """The occ3d preset shrunk for tests: a 50 x 50 x 4 volume (1.6 m voxels), 16 channels, cascade 4."""
    from tacocc.model.config import occ3d

    o = occ3d()
    c = 16
    fuser = FuserConfig(channels=c, mode="dynamic", k_candidates=(1, 2))
    return replace(
        o,
        name="micro-occ3d",
        image=replace(
            o.image,
            voxel_size=(1.6, 1.6, 1.6),
            context_channels=c,
            neck_channels=32,
            depth_net_channels=32,
            depth_step=2.0,
        ),
        lidar=replace(o.lidar, out_shape=(50, 50, 4), **ON_THE_PRESETS_GRID),
        fuser=fuser,
        head=replace(o.head, in_channels=fuser.out_channels, channels=16, cascade_ratio=4),
    )
