"""LSS ops: frustum points against a hand-built camera, voxel_pool against a slow per-point loop
(forward and gradients), dropping of outside points, gradcheck, and lidar depth targets."""

from __future__ import annotations

import math

import pytest
import torch

from tacocc.grid import GridSpec
from tacocc.ops.lss import depth_bins, depth_loss, depth_to_bin, frustum_points, lidar_depth_targets, voxel_pool

torch.set_num_threads(2)

# lidar (x right, y forward, z up) -> camera (x right, y down, z forward) for a camera looking along +y
R_FORWARD = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
CAM_CENTRE = torch.tensor([0.5, 0.0, 1.0], dtype=torch.float64)  # camera position in the lidar frame


def forward_camera(f: float = 2.0, c: float = 2.0) -> torch.Tensor:
    """(4, 4) ``[K 0; 0 1] @ lidar_to_camera`` for a 4 x 4 image, fx = fy = f, principal point (c, c)."""
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R_FORWARD
    T[:3, 3] = -R_FORWARD @ CAM_CENTRE
    V = torch.eye(4, dtype=torch.float64)
    V[:3, :3] = torch.tensor([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return V @ T


def cam_to_lidar(x: float, y: float, z: float) -> list:
    """A camera-frame point of :func:`forward_camera` in the lidar frame (x, z, -y) + centre."""
    return [x + 0.5, z, -y + 1.0]


def test_depth_bins_count_and_values():
    b = depth_bins(1.0, 50.0, 1.0)
    assert b.numel() == 50 and b[0] == 1.0 and b[-1] == 50.0
    b = depth_bins(1.0, 60.0, 0.5)
    assert b.numel() == 119 and b[1] == 1.5 and b[-1] == 60.0
    assert depth_bins(4.0, 45.0, 1.0).numel() == 42
    with pytest.raises(ValueError):
        depth_bins(0.0, 10.0, 1.0)


def test_frustum_points_hand_camera():
    # 4 x 4 image, 2 x 2 features: centres at u, v in {1, 3}; with f = 2, c = 2 a feature centre at
    # depth d sits at camera x = (u - 2) d / 2 = -+d/2, y = -+d/2
    M = forward_camera()[None, None].float()
    pts = frustum_points(M, (2, 2), (4, 4), torch.tensor([4.5, 6.5]))
    assert pts.shape == (1, 1, 2, 2, 2, 3) and pts.dtype == torch.float32
    expected = torch.tensor(
        [
            [
                [cam_to_lidar(-d / 2, -d / 2, d), cam_to_lidar(d / 2, -d / 2, d)],
                [cam_to_lidar(-d / 2, d / 2, d), cam_to_lidar(d / 2, d / 2, d)],
            ]
            for d in (4.5, 6.5)
        ]
    )
    torch.testing.assert_close(pts[0, 0], expected.float(), atol=1e-5, rtol=0)
    # (row 0, column 0) at 4.5 m: lidar (-1.75, 4.5, 3.25)
    torch.testing.assert_close(pts[0, 0, 0, 0, 0], torch.tensor([-1.75, 4.5, 3.25]), atol=1e-5, rtol=0)
    # and the points project back onto their pixel centres
    hom = torch.cat([pts, torch.ones_like(pts[..., :1])], -1).double()
    proj = torch.einsum("ij,dhwj->dhwi", forward_camera(), hom[0, 0])
    torch.testing.assert_close(
        proj[..., 0] / proj[..., 2], torch.tensor([1.0, 3.0]).expand(2, 2, 2).double(), atol=1e-5, rtol=0
    )


def test_voxel_pool_hand_camera_lands_in_counted_voxels():
    grid = GridSpec((-4.0, 0.0, -2.0, 4.0, 8.0, 4.0), (1.0, 1.0, 1.0))  # 8 x 8 x 6
    M = forward_camera()[None, None].float()
    pts = frustum_points(M, (2, 2), (4, 4), torch.tensor([4.5, 6.5]))
    probs = torch.tensor([[0.25, 0.5], [0.75, 1.0]])[None, :, :].expand(2, 2, 2).clone()  # (D, Hf, Wf)
    probs[1] = 1.0 - probs[0]
    context = torch.arange(1.0, 13.0).view(3, 2, 2)  # (C, Hf, Wf)
    volume, hits = voxel_pool(pts, probs[None, None], context[None, None], grid)
    # 4.5 m: x = 0.5 -+ 2.25 -> {-1.75, 2.75} -> i {2, 6}; y = 4.5 -> j 4; z = 1 -+ 2.25 -> {3.25, -1.25} -> k {5, 0}
    # 6.5 m: z = 1 -+ 3.25 = {4.25, -2.25} leaves [-2, 4): all four points are dropped
    cells = {(2, 4, 5): (0, 0), (6, 4, 5): (0, 1), (2, 4, 0): (1, 0), (6, 4, 0): (1, 1)}
    assert int(hits.sum()) == 4
    for (i, j, k), (r, c) in cells.items():
        assert hits[0, i, j, k] == 1
        torch.testing.assert_close(volume[0, :, i, j, k], probs[0, r, c] * context[:, r, c])
    mask = torch.zeros(8, 8, 6, dtype=torch.bool)
    for ijk in cells:
        mask[ijk] = True
    assert volume[0][:, ~mask].abs().max() == 0


def reference_pool(points, probs, context, grid):
    """One Python iteration per frustum point."""
    B, N, D, hf, wf, _ = points.shape
    X, Y, Z = grid.shape
    vol = torch.zeros(B, context.shape[2], X, Y, Z, dtype=context.dtype)
    hits = torch.zeros(B, X, Y, Z, dtype=torch.long)
    lo, size = grid.lower, grid.size
    for b in range(B):
        for n in range(N):
            for d in range(D):
                for i in range(hf):
                    for j in range(wf):
                        p = points[b, n, d, i, j].tolist()
                        idx = [math.floor((p[a] - lo[a]) / size[a]) for a in range(3)]
                        if all(0 <= idx[a] < (X, Y, Z)[a] for a in range(3)):
                            vol[b, :, idx[0], idx[1], idx[2]] = (
                                vol[b, :, idx[0], idx[1], idx[2]] + probs[b, n, d, i, j] * context[b, n, :, i, j]
                            )
                            hits[b, idx[0], idx[1], idx[2]] += 1
    return vol, hits


def random_case(dtype=torch.float32, seed=0, shape=(2, 2, 3, 2, 3), channels=4):
    gen = torch.Generator().manual_seed(seed)
    B, N, D, hf, wf = shape
    grid = GridSpec((-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), (1.0, 1.0, 1.0))  # 4 x 4 x 2: many collisions
    points = (torch.rand(*shape, 3, generator=gen, dtype=torch.float64) * 2 - 1) * torch.tensor(
        [3.0, 3.0, 1.5], dtype=torch.float64
    )
    probs = torch.rand(*shape, generator=gen, dtype=torch.float64).softmax(dim=2)
    context = torch.randn(B, N, channels, hf, wf, generator=gen, dtype=torch.float64)
    return points.to(dtype), probs.to(dtype), context.to(dtype), grid


@pytest.mark.parametrize("max_values", [1 << 26, 10])  # one index_add_, and chunks of 2 points
def test_voxel_pool_matches_reference_loop_forward_and_backward(max_values):
    points, probs, context, grid = random_case()
    weight = torch.randn(2, 4, 4, 4, 2, generator=torch.Generator().manual_seed(1))
    p1, c1 = probs.clone().requires_grad_(), context.clone().requires_grad_()
    vol, hits = voxel_pool(points, p1, c1, grid, max_values=max_values)
    p2, c2 = probs.clone().requires_grad_(), context.clone().requires_grad_()
    ref_vol, ref_hits = reference_pool(points, p2, c2, grid)
    assert 0 < int(hits.sum()) < points[..., 0].numel()  # some points inside, some outside
    assert int(hits.max()) >= 2  # and voxels that collect several
    assert torch.equal(hits, ref_hits)
    torch.testing.assert_close(vol, ref_vol, atol=1e-6, rtol=1e-5)
    (vol * weight).sum().backward()
    (ref_vol * weight).sum().backward()
    torch.testing.assert_close(p1.grad, p2.grad, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(c1.grad, c2.grad, atol=1e-6, rtol=1e-5)


def test_points_outside_the_grid_are_dropped():
    grid = GridSpec((0.0, 0.0, 0.0, 2.0, 2.0, 2.0), (1.0, 1.0, 1.0))
    pts = torch.tensor(
        [
            [0.0, 0.0, 0.0],  # lower corner: inside, voxel (0, 0, 0)
            [2.0, 0.5, 0.5],  # upper face: outside (half-open)
            [-1e-4, 0.5, 0.5],  # just below
            [0.5, 0.5, 7.0],  # above
            [float("nan"), 0.5, 0.5],
            [float("inf"), 0.5, 0.5],
            [1.5, 1.999, 1.5],  # inside, voxel (1, 1, 1)
        ]
    ).view(1, 1, 7, 1, 1, 3)
    probs = torch.ones(1, 1, 7, 1, 1)
    context = torch.full((1, 1, 2, 1, 1), 3.0)
    vol, hits = voxel_pool(pts, probs, context, grid)
    assert int(hits.sum()) == 2 and hits[0, 0, 0, 0] == 1 and hits[0, 1, 1, 1] == 1
    assert vol.sum() == 12.0 and vol[0, :, 0, 0, 0].tolist() == [3.0, 3.0]


def test_voxel_pool_gradcheck_float64():
    points, probs, context, grid = random_case(torch.float64, seed=3, shape=(1, 2, 2, 2, 2), channels=3)
    probs.requires_grad_()
    context.requires_grad_()
    assert torch.autograd.gradcheck(lambda p, c: voxel_pool(points, p, c, grid, max_values=6)[0], (probs, context))


def test_voxel_pool_accumulates_half_precision_in_float32():
    points, probs, context, grid = random_case()
    c16 = context.to(torch.bfloat16).requires_grad_()
    vol, _ = voxel_pool(points, probs, c16, grid)
    ref, _ = voxel_pool(points, probs, c16.detach().float(), grid)
    assert vol.dtype == torch.float32
    torch.testing.assert_close(vol, ref)
    vol.sum().backward()
    assert c16.grad.dtype == torch.bfloat16


def test_voxel_pool_is_deterministic_on_cpu():
    points, probs, context, grid = random_case(seed=5, shape=(2, 6, 16, 9, 16), channels=16)  # 27,648 points
    runs = [voxel_pool(points, probs, context, grid)[0] for _ in range(3)]
    assert torch.equal(runs[0], runs[1]) and torch.equal(runs[0], runs[2])


def test_voxel_pool_rejects_mismatched_shapes():
    points, probs, context, grid = random_case()
    with pytest.raises(ValueError, match="depth_probs"):
        voxel_pool(points, probs[:, :, :2], context, grid)
    with pytest.raises(ValueError, match="context"):
        voxel_pool(points, probs, context[:, :1], grid)


def test_depth_to_bin_nearest_centre_and_edges():
    bins = depth_bins(1.0, 10.0, 1.0)  # centres 1..10, edges 0.5 .. 10.5
    d = torch.tensor([0.49, 0.5, 1.49, 1.5, 7.4, 10.49, 10.5, float("inf"), float("nan")])
    assert depth_to_bin(d, bins).tolist() == [-1, 0, 0, 1, 6, 9, -1, -1, -1]


def test_lidar_depth_targets_pick_the_nearest_return():
    M = forward_camera()[None, None].float().expand(2, 1, 4, 4)
    bins = depth_bins(1.0, 10.0, 1.0)
    # a camera point (x, y, z) lands on u = 2 x / z + 2, v = 2 y / z + 2
    pts = torch.tensor(
        [
            cam_to_lidar(-0.5 * 5, -0.5 * 5, 5.0),  # feature (0, 0) at 5 m
            cam_to_lidar(-0.5 * 3, -0.5 * 3, 3.0),  # feature (0, 0) at 3 m: the nearest -> bin 2
            cam_to_lidar(-0.5 * 8, -0.6 * 8, 8.0),  # feature (0, 0) at 8 m
            cam_to_lidar(0.5 * 7.4, 0.5 * 7.4, 7.4),  # feature (1, 1) at 7.4 m -> bin 6
            cam_to_lidar(-1.0, 1.0, -2.0),  # behind the camera (would map to feature (0, 1)): ignored
            cam_to_lidar(-0.5 * 20, 0.5 * 20, 20.0),  # feature (1, 0) at 20 m: beyond the bins -> -1
            cam_to_lidar(1.5 * 4, 0.0, 4.0),  # u = 5: outside the image
        ]
    )
    extra = torch.zeros(pts.shape[0], 2)  # intensity, time lag columns are ignored
    targets = lidar_depth_targets([torch.cat([pts, extra], 1), torch.zeros(0, 5)], M, (2, 2), (4, 4), bins)
    assert targets.shape == (2, 1, 2, 2) and targets.dtype == torch.long
    assert targets[0, 0].tolist() == [[2, -1], [-1, 6]]
    assert (targets[1] == -1).all()


def test_depth_loss_ignores_unlabelled_pixels():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(1, 2, 5, 2, 3, generator=gen, requires_grad=True)
    targets = torch.full((1, 2, 2, 3), -1, dtype=torch.long)
    targets[0, 0, 1, 2] = 4
    targets[0, 1, 0, 0] = 1
    expected = -(logits[0, 0, :, 1, 2].log_softmax(0)[4] + logits[0, 1, :, 0, 0].log_softmax(0)[1]) / 2
    torch.testing.assert_close(depth_loss(logits, targets), expected)
    empty = depth_loss(logits, torch.full_like(targets, -1))
    assert empty.item() == 0.0 and empty.requires_grad
