"""Lidar branch: output sites and shapes, gradients, locality, batch independence, thread determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tacocc.grid import GridSpec
from tacocc.model.lidar_branch import (
    LidarBranch,
    LidarBranchConfig,
    LidarVolume,
    SparseBatchNorm,
    normalize_voxel_features,
    paper_lidar_branch,
    tiny_lidar_branch,
)
from tacocc.model.voxels import Voxels, collate_voxels
from tacocc_prep.lidar import voxelize

# 16 m x 16 m x 4 m; output 8 x 8 x 2 (2 m voxels), input 32 x 32 x 4 (0.5 x 0.5 x 1 m)
SMALL = LidarBranchConfig(
    pc_range=(-8.0, -8.0, -2.0, 8.0, 8.0, 2.0),
    out_shape=(8, 8, 2),
    num_stages=2,
    z_stride_stages=1,
    channels=(4, 8, 8),
    out_channels=6,
    blocks_per_stage=1,
)


def cloud(n: int, seed: int, lo=(-8.0, -8.0, -2.0), hi=(8.0, 8.0, 2.0), outside: float = 0.0) -> torch.Tensor:
    """(n, 5) x, y, z, intensity, time_lag uniform in the box [lo, hi), a fraction ``outside`` out of range."""
    gen = torch.Generator().manual_seed(seed)
    lo_t, hi_t = torch.tensor(lo), torch.tensor(hi)
    xyz = lo_t + torch.rand(n, 3, generator=gen) * (hi_t - lo_t)
    far = torch.rand(n, generator=gen) < outside
    xyz[far, 0] += 40.0
    extra = torch.rand(n, 2, generator=gen) * torch.tensor([255.0, 0.5])
    return torch.cat([xyz, extra], 1)


def randomize_norms(model: torch.nn.Module, seed: int) -> None:
    """Non-trivial running statistics and affine parameters, so eval-mode norms are not the identity."""
    gen = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, SparseBatchNorm):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=gen) * 0.3)
            m.running_var.copy_(torch.rand(n, generator=gen) + 0.5)
            with torch.no_grad():
                m.weight.copy_(torch.rand(n, generator=gen) + 0.5)
                m.bias.copy_(torch.randn(n, generator=gen) * 0.3)


def model(cfg: LidarBranchConfig = SMALL, seed: int = 0, dtype=torch.float64) -> LidarBranch:
    torch.manual_seed(seed)
    m = LidarBranch(cfg).to(dtype)
    randomize_norms(m, seed)
    return m


def sample_rows(vol: LidarVolume, b: int):
    keep = vol.coords[:, 0] == b
    return vol.coords[keep, 1:], vol.features[keep]


def test_presets_and_grids():
    tiny, paper = tiny_lidar_branch(), paper_lidar_branch()
    assert tiny.out_shape == (100, 100, 8) and tiny.input_shape == (400, 400, 16)
    assert tiny.input_grid.voxel_size == (0.25, 0.25, 0.5) and tiny.output_grid.voxel_size == (1.0, 1.0, 1.0)
    assert paper.out_shape == (128, 128, 16) and paper.input_shape == (1024, 1024, 64)
    assert paper.output_grid.voxel_size == (0.78125, 0.78125, 0.5)
    assert paper.in_point_features == 5 and paper.voxel_features == 9
    assert [SMALL.stage_stride(i) for i in range(2)] == [(2, 2, 2), (2, 2, 1)]
    with pytest.raises(ValueError, match="channels must be num_stages"):
        LidarBranchConfig(channels=(16, 32))
    with pytest.raises(ValueError, match="z_stride_stages"):
        LidarBranchConfig(z_stride_stages=3)
    with pytest.raises(ValueError, match="down_kernel_size"):
        LidarBranchConfig(down_kernel_size=4)
    with pytest.raises(ValueError, match="out_shape"):
        LidarBranchConfig(out_shape=(100, 100))


def test_output_sites_are_the_occupied_output_voxels():
    pts = [cloud(400, 1, outside=0.2), cloud(0, 2), cloud(30, 3, lo=(-8.0, 4.0, -2.0), hi=(-4.0, 8.0, 0.0))]
    vol = model()(pts)
    assert vol.spatial_shape == (8, 8, 2) and vol.batch_size == 3
    assert vol.features.shape == (vol.coords.shape[0], 6) and vol.coords.dtype == torch.int64
    # independent: the output-grid voxels holding in-range points, via GridSpec in numpy
    grid = SMALL.output_grid
    expect = []
    for b, p in enumerate(pts):
        xyz = p[:, :3].numpy().astype(np.float64)
        idx = grid.world_to_index(xyz[grid.contains_points(xyz)])
        expect += [[b] + v for v in np.unique(idx, axis=0).tolist()]
    assert vol.coords.tolist() == sorted(expect)
    dense = vol.to_dense()
    assert dense.shape == (3, 6, 8, 8, 2)
    c = vol.coords
    assert torch.equal(dense[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]], vol.features)
    mask = torch.zeros(3, 8, 8, 2, dtype=torch.bool)
    mask[c[:, 0], c[:, 1], c[:, 2], c[:, 3]] = True
    assert bool((dense.permute(0, 2, 3, 4, 1)[~mask] == 0).all())
    centres = vol.centers()
    assert torch.allclose(centres[0], torch.tensor(grid.index_to_world(c[:1, 1:].numpy())[0], dtype=torch.float64))


def test_kernel_3_sites_contain_the_occupied_voxels():
    cfg = LidarBranchConfig(
        pc_range=SMALL.pc_range,
        out_shape=(8, 8, 2),
        num_stages=2,
        z_stride_stages=1,
        channels=(4, 8, 8),
        out_channels=6,
        down_kernel_size=3,
    )
    pts = [cloud(200, 4)]
    occupied = set(map(tuple, model(SMALL)(pts).coords.tolist()))
    sites = set(map(tuple, model(cfg)(pts).coords.tolist()))
    assert occupied < sites  # padding 1 reaches one voxel further


def test_forward_backward_reaches_the_first_conv():
    m = LidarBranch(SMALL).train()
    vol = m([cloud(500, 5), cloud(300, 6)])
    (vol.features * torch.linspace(-1, 1, vol.features.shape[1])).sum().backward()
    g = m.stem.conv.weight.grad
    assert g is not None and bool(torch.isfinite(g).all()) and float(g.abs().sum()) > 0
    assert all(p.grad is not None for p in m.parameters())
    assert all(
        float(m.running_var.sum()) != m.num_features for m in m.modules() if isinstance(m, SparseBatchNorm)
    )  # running stats were updated


def test_output_depends_only_on_points_in_the_receptive_field():
    # one stage, so the reach is small next to the grid: stem (1 SubM) + a block (2 SubM) at 0.5 m,
    # a block (2 SubM) at 1 m; the stride-2 kernel-2 conv adds no reach beyond the output cell
    cfg = LidarBranchConfig(
        pc_range=(-8.0, -8.0, -2.0, 8.0, 8.0, 2.0),
        out_shape=(16, 16, 2),
        num_stages=1,
        z_stride_stages=1,
        channels=(4, 8),
        out_channels=6,
    )
    reach = 3 * torch.tensor(cfg.input_grid.size) + 2 * torch.tensor(cfg.output_grid.size)  # (3.5, 3.5, 7) m
    m = model(cfg).eval()
    near = cloud(300, 7, lo=(-8.0, -8.0, -2.0), hi=(-3.0, -3.0, 2.0))
    far = cloud(200, 8, lo=(4.0, 4.0, -2.0), hi=(8.0, 8.0, 2.0))
    moved = far.clone()
    moved[:, 1] -= 11.0  # to y in [-7, -3): still > reach from the near points' voxels along x
    out_a, out_b = m([torch.cat([near, far])]), m([torch.cat([near, moved])])
    grid = cfg.output_grid
    lo = torch.tensor(grid.lower) + out_a.coords[:, 1:].double() * torch.tensor(grid.size)
    hi = lo + torch.tensor(grid.size)

    def untouched(points):  # output voxels whose cell grown by the reach holds none of ``points``
        p = points[:, :3].double()
        inside = ((p[None] >= lo[:, None] - reach - 1e-6) & (p[None] < hi[:, None] + reach + 1e-6)).all(-1)
        return ~inside.any(1)

    keep = untouched(far) & untouched(moved)
    assert int(keep.sum()) >= 10
    rows_b = {tuple(c): i for i, c in enumerate(out_b.coords.tolist())}
    idx_b = torch.tensor([rows_b[tuple(c)] for c in out_a.coords[keep].tolist()])
    torch.testing.assert_close(out_a.features[keep], out_b.features[idx_b], rtol=1e-12, atol=1e-12)
    # and the check can fail: moving a near point within its own voxel changes that voxel's output
    nudged = near.clone()
    nudged[0, 3] += 100.0  # intensity
    out_c = m([torch.cat([nudged, far])])
    assert not torch.allclose(out_a.features[keep], out_c.features[keep])


def test_batch_of_two_equals_two_batches_of_one():
    m = model().eval()
    a, b = cloud(400, 9), cloud(250, 10, outside=0.1)
    both = m([a, b])
    for i, p in enumerate((a, b)):
        alone = m([p])
        coords_i, feats_i = sample_rows(both, i)
        assert torch.equal(coords_i, alone.coords[:, 1:]) and bool((alone.coords[:, 0] == 0).all())
        torch.testing.assert_close(feats_i, alone.features, rtol=1e-12, atol=1e-12)


def test_thread_count_does_not_change_the_output():
    cfg = LidarBranchConfig(
        pc_range=(-16.0, -16.0, -2.0, 16.0, 16.0, 2.0),
        out_shape=(16, 16, 4),
        num_stages=2,
        z_stride_stages=1,
        channels=(16, 16, 32),
        out_channels=32,
    )
    pts = [cloud(20000, 11, lo=(-16.0, -16.0, -2.0), hi=(16.0, 16.0, 2.0)), cloud(5000, 12)]
    before = torch.get_num_threads()
    outs = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            torch.manual_seed(0)
            m = LidarBranch(cfg).train()  # train mode: batch statistics
            vol = m(pts)
            outs.append((vol.coords, vol.features.detach(), m.stem.norm.running_var.clone()))
    finally:
        torch.set_num_threads(before)
    assert outs[0][1].shape[0] > 500
    for x, y in zip(*outs):
        assert torch.equal(x, y)


def test_sparse_batch_norm_matches_batchnorm1d():
    gen = torch.Generator().manual_seed(13)
    x = torch.randn(3000, 8, generator=gen, dtype=torch.float64) * 2 + 1
    ours, ref = SparseBatchNorm(8, momentum=0.1).double(), torch.nn.BatchNorm1d(8, momentum=0.1).double()
    for _ in range(2):
        torch.testing.assert_close(ours(x), ref(x))
    torch.testing.assert_close(ours.running_mean, ref.running_mean)
    torch.testing.assert_close(ours.running_var, ref.running_var)
    ours.eval(), ref.eval()
    torch.testing.assert_close(ours(x[:5]), ref(x[:5]))
    ours.train()
    lone = ours(x[:1])  # BatchNorm1d raises here; a lone voxel normalises to the bias
    torch.testing.assert_close(lone, ours.bias.detach().expand(1, 8))
    assert ours(x[:0]).shape == (0, 8)


def test_normalize_voxel_features_by_hand():
    grid = GridSpec((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.25, 0.25, 0.5))
    feats = torch.tensor([[25.0, -50.0, 3.0, 255.0, 0.5, 0.125, -0.125, 0.25, 3.0]])
    out = normalize_voxel_features(feats, grid, (1 / 255, 2.0))
    expect = torch.tensor([[0.5, -1.0, 1.0, 1.0, 1.0, 0.5, -0.5, 0.5, float(np.log(4.0))]])
    torch.testing.assert_close(out, expect)


def test_empty_input_and_bad_input():
    m = model()
    vol = m([cloud(10, 14, outside=1.0)])  # every point out of range
    assert vol.coords.shape == (0, 4) and vol.features.shape == (0, 6) and vol.to_dense().shape == (1, 6, 8, 8, 2)
    with pytest.raises(ValueError, match=r"points\[1\] must be \(N, 5\)"):
        m([cloud(10, 15), torch.zeros(4, 4)])
    with pytest.raises(ValueError, match="non-empty sequence"):
        m([])


# --- the cache's voxels --------------------------------------------------------------------------------
def _cached(points, grid: GridSpec) -> Voxels:
    """What the loader builds from a cache: prep's voxels of each sample, through the cache's columns."""
    samples = []
    for p in points:
        vox = voxelize(p.numpy(), grid)
        samples.append(
            {
                "voxel_coords": vox.coords.astype(np.uint16),
                "voxel_counts": vox.counts,
                "voxel_features": vox.features[:, :-1],
                "voxel_grid": grid,
            }
        )
    voxels = collate_voxels(samples)
    assert voxels is not None
    return voxels


def test_cached_voxels_give_the_output_of_the_points_bit_for_bit():
    """Prep's voxels on the branch's input grid are its dynamic voxels of the same float32 points: the
    encoder's input, its output and the gradients are the same, in training (batch statistics) too."""
    pts = [cloud(3000, 1, outside=0.1), cloud(40, 2), cloud(2500, 3)]
    pts[1][:20, :3] = torch.tensor([0.1, 0.2, 0.3])  # 20 points in one voxel
    voxels = _cached(pts, SMALL.input_grid)
    for train in (True, False):
        a, b = model(dtype=torch.float32), model(dtype=torch.float32)
        a.train(train), b.train(train)
        x_points, x_voxels = a.voxelize(pts), b.voxelize(None, voxels)
        assert torch.equal(x_points.coords, x_voxels.coords) and torch.equal(x_points.features, x_voxels.features)
        out_p, out_v = a(pts), b(voxels=voxels)
        assert torch.equal(out_p.coords, out_v.coords) and torch.equal(out_p.features, out_v.features)
        out_p.features.square().sum().backward()
        out_v.features.square().sum().backward()
        for (name, pa), pb in zip(a.named_parameters(), b.parameters()):
            assert torch.equal(pa.grad, pb.grad), name


def test_voxels_on_another_grid_give_way_to_the_points_or_an_error():
    pts = [cloud(500, 4)]
    coarse = GridSpec(SMALL.pc_range, (1.0, 1.0, 1.0))
    m = model(dtype=torch.float32)
    other = _cached(pts, coarse)
    assert torch.equal(m.voxelize(pts, other).features, m.voxelize(pts).features)  # the points' voxels
    with pytest.raises(ValueError, match=r"voxels on GridSpec.*not its input grid.*no points"):
        m.voxelize(None, other)
    with pytest.raises(ValueError, match="no voxels, and no points"):
        m.voxelize(None, None)
