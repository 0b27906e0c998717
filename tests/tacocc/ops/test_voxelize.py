"""Dynamic voxelization: tiny clouds counted by hand, range edges, and a slow per-point reference."""

from __future__ import annotations

import math

import pytest
import torch

from tacocc.grid import GridSpec
from tacocc.ops.voxelize import dynamic_voxelize

# 4 x 2 x 1 voxels of 1 m over x in [0, 4), y in [-1, 1), z in [0, 1)
SMALL = GridSpec((0.0, -1.0, 0.0, 4.0, 1.0, 1.0), (1.0, 1.0, 1.0))


def slow_voxelize(points_list, grid: GridSpec):
    """Per-point Python reference: a dict from voxel to its points, then means (float64 throughout)."""
    voxels = {}
    assignment = []
    lo, size, shape = grid.lower, grid.size, grid.shape
    for b, pts in enumerate(points_list):
        for p in pts.double().tolist():
            if not all(lo[a] <= p[a] < grid.upper[a] for a in range(3)):
                assignment.append(None)
                continue
            idx = tuple(min(int(math.floor((p[a] - lo[a]) / size[a])), shape[a] - 1) for a in range(3))
            voxels.setdefault((b,) + idx, []).append(p)
            assignment.append((b,) + idx)
    keys = sorted(voxels)
    row = {k: i for i, k in enumerate(keys)}
    feats = []
    for k in keys:
        pts = torch.tensor(voxels[k], dtype=torch.float64)
        mean = pts.mean(0)
        centre = torch.tensor([lo[a] + (k[a + 1] + 0.5) * size[a] for a in range(3)], dtype=torch.float64)
        feats.append(torch.cat([mean, mean[:3] - centre, torch.tensor([float(len(pts))], dtype=torch.float64)]))
    coords = torch.tensor(keys, dtype=torch.long).reshape(-1, 4)
    width = points_list[0].shape[1] + 4
    features = torch.stack(feats) if feats else torch.zeros(0, width, dtype=torch.float64)
    p2v = torch.tensor([-1 if a is None else row[a] for a in assignment], dtype=torch.long)
    return coords, features, p2v


def test_hand_counted_cloud_and_range_edges():
    pts = torch.tensor(
        [
            [0.0, -1.0, 0.0, 10.0],  # the lower corner: inside, voxel (0, 0, 0)
            [0.5, -0.5, 0.5, 20.0],  # voxel (0, 0, 0) too
            [3.99, 0.99, 0.99, 1.0],  # voxel (3, 1, 0)
            [4.0, 0.0, 0.5, 1.0],  # x == x_max: outside
            [1.0, 1.0, 0.5, 1.0],  # y == y_max: outside
            [2.5, 0.5, 1.0, 1.0],  # z == z_max: outside
            [-0.01, 0.0, 0.5, 1.0],  # just below x_min: outside
            [2.0, 0.0, 0.0, 6.0],  # voxel (2, 1, 0): on a voxel boundary, goes up
            [float("nan"), 0.0, 0.5, 1.0],  # not finite: outside
        ]
    )
    coords, feats, p2v = dynamic_voxelize([pts], SMALL)
    assert coords.tolist() == [[0, 0, 0, 0], [0, 2, 1, 0], [0, 3, 1, 0]]
    assert p2v.tolist() == [0, 0, 2, -1, -1, -1, -1, 1, -1]
    assert feats.shape == (3, 4 + 4) and feats.dtype == torch.float32
    # voxel (0, 0, 0): mean of (0, -1, 0, 10) and (0.5, -0.5, 0.5, 20); centre (0.5, -0.5, 0.5); 2 points
    assert torch.allclose(feats[0], torch.tensor([0.25, -0.75, 0.25, 15.0, -0.25, -0.25, -0.25, 2.0]))
    # voxel (2, 1, 0): the point (2, 0, 0) itself; centre (2.5, 0.5, 0.5); 1 point
    assert torch.allclose(feats[1], torch.tensor([2.0, 0.0, 0.0, 6.0, -0.5, -0.5, -0.5, 1.0]))
    assert torch.allclose(feats[2, 4:7], torch.tensor([0.49, 0.49, 0.49]), atol=1e-6)


def test_batch_index_sorting_and_empty_samples():
    a = torch.tensor([[3.5, 0.5, 0.5], [0.5, 0.5, 0.5]])
    b = torch.tensor([[0.5, -0.5, 0.5], [0.6, -0.4, 0.4], [9.0, 0.0, 0.0]])
    empty = torch.zeros(0, 3)
    coords, feats, p2v = dynamic_voxelize([a, empty, b], SMALL)
    # sorted by (batch, x, y, z), whatever the input order; the empty sample has no voxels
    assert coords.tolist() == [[0, 0, 1, 0], [0, 3, 1, 0], [2, 0, 0, 0]]
    assert p2v.tolist() == [1, 0, 2, 2, -1]
    assert feats[:, -1].tolist() == [1.0, 1.0, 2.0]
    coords, feats, p2v = dynamic_voxelize([empty], SMALL)
    assert coords.shape == (0, 4) and feats.shape == (0, 7) and p2v.shape == (0,)
    coords, feats, p2v = dynamic_voxelize([torch.tensor([[5.0, 0.0, 0.0]])], SMALL)
    assert coords.shape == (0, 4) and p2v.tolist() == [-1]


def test_point_just_below_upper_bound_stays_in_the_last_voxel():
    # 0.1 m voxels: float64 (x - lo) / size can round a value just below x_max up to the voxel count
    grid = GridSpec((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.1, 0.1, 0.1))
    below = torch.nextafter(torch.tensor(50.0, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64))
    pts = torch.tensor([[below.item(), 49.95, 2.95]], dtype=torch.float64)
    coords, _, p2v = dynamic_voxelize([pts], grid)
    assert coords.tolist() == [[0, 999, 999, 79]] and p2v.tolist() == [0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_slow_reference_on_random_clouds(seed):
    gen = torch.Generator().manual_seed(seed)
    grid = GridSpec((-4.0, -4.0, -1.0, 4.0, 4.0, 1.0), (1.0, 0.5, 0.5))
    clouds = []
    for n in (300, 0, 150):
        xyz = (torch.rand(n, 3, generator=gen) - 0.5) * torch.tensor([10.0, 10.0, 3.0])  # some fall outside
        xyz[: n // 10] = torch.round(xyz[: n // 10] * 2) / 2  # points exactly on voxel faces
        extra = torch.rand(n, 2, generator=gen) * torch.tensor([255.0, 0.5])
        clouds.append(torch.cat([xyz, extra], 1))
    coords, feats, p2v = dynamic_voxelize(clouds, grid)
    ref_coords, ref_feats, ref_p2v = slow_voxelize(clouds, grid)
    assert ref_coords.shape[0] > 50
    assert torch.equal(coords, ref_coords)
    assert torch.equal(p2v, ref_p2v)
    torch.testing.assert_close(feats.double(), ref_feats, rtol=1e-6, atol=1e-4)
    # every point inside the grid is counted: no cap per voxel
    assert int(feats[:, -1].sum()) == int((p2v >= 0).sum())


def test_deterministic_across_thread_counts():
    gen = torch.Generator().manual_seed(3)
    pts = torch.cat([(torch.rand(60000, 3, generator=gen) - 0.5) * 8, torch.rand(60000, 2, generator=gen)], 1)
    grid = GridSpec((-4.0, -4.0, -4.0, 4.0, 4.0, 4.0), (0.5, 0.5, 0.5))  # ~15 points per voxel
    before = torch.get_num_threads()
    try:
        outs = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            outs.append(dynamic_voxelize([pts, pts[:1000]], grid))
    finally:
        torch.set_num_threads(before)
    for a, b in zip(*outs):
        assert torch.equal(a, b)


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="non-empty sequence"):
        dynamic_voxelize([], SMALL)
    with pytest.raises(ValueError, match="non-empty sequence"):
        dynamic_voxelize(torch.zeros(4, 3), SMALL)
    with pytest.raises(ValueError, match=r"points_list\[1\] must be an \(N, C >= 3\)"):
        dynamic_voxelize([torch.zeros(2, 3), torch.zeros(2, 2)], SMALL)
    with pytest.raises(ValueError, match=r"points_list\[1\] is"):
        dynamic_voxelize([torch.zeros(2, 3), torch.zeros(2, 4)], SMALL)
    with pytest.raises(ValueError, match="floating point"):
        dynamic_voxelize([torch.zeros(2, 3, dtype=torch.long)], SMALL)
