"""ImageBranch: output shapes, gradients into the backbone, occupied voxels inside the camera frusta
(checked by projecting voxel corners, and against an independent numpy lift), ImageNet normalisation,
backbone weights, and the paper-size configuration."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tacocc.errors import DataError
from tacocc.model.image_branch import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    ImageBranch,
    ImageBranchConfig,
    count_parameters,
    merge_levels,
    paper_image_branch,
    tiny_image_branch,
)
from tacocc.model.resnet import ResNet

torch.set_num_threads(2)

H, W = 64, 112
LIDAR_TO_CAM_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # camera looking along +y


def small_config(**kw) -> ImageBranchConfig:
    base = dict(
        image_size=(H, W),
        backbone_depth=18,
        neck_channels=16,
        depth_net_channels=16,
        context_channels=8,
        depth_min=1.0,
        depth_max=12.0,
        depth_step=1.0,
        pc_range=(-10.0, -10.0, -2.0, 10.0, 10.0, 2.0),
        voxel_size=(1.0, 1.0, 1.0),
    )
    base.update(kw)
    return ImageBranchConfig(**base)


def camera_rig(yaws=(0.0, 100.0), f=56.0) -> torch.Tensor:
    """(1, N, 4, 4) lidar -> image for cameras at small offsets from the lidar, yawed (degrees) about +z."""
    mats = []
    for n, yaw in enumerate(yaws):
        a = np.deg2rad(yaw)
        rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        rot = LIDAR_TO_CAM_AXES @ rz.T  # the camera's forward axis is rz @ (0, 1, 0)
        centre = np.array([0.3 + 0.1 * n, 0.2, 0.7])
        T = np.eye(4)
        T[:3, :3] = rot
        T[:3, 3] = -rot @ centre
        V = np.eye(4)
        V[:3, :3] = [[f, 0.0, W / 2], [0.0, f, H / 2], [0.0, 0.0, 1.0]]
        mats.append(V @ T)
    return torch.tensor(np.stack(mats)[None], dtype=torch.float32)


@pytest.fixture(scope="module")
def branch_and_output():
    torch.manual_seed(0)
    cfg = small_config()
    branch = ImageBranch(cfg)
    images = torch.rand(1, 2, 3, H, W)
    M = camera_rig()
    out = branch(images, M)
    return cfg, branch, images, M, out


def test_output_shapes(branch_and_output):
    cfg, branch, _, _, out = branch_and_output
    assert cfg.feature_hw == (4, 7) and cfg.grid.shape == (20, 20, 4) and branch.num_bins == 12
    assert out.features.shape == (1, 8, 20, 20, 4) and out.features.dtype == torch.float32
    assert out.occupied.shape == (1, 20, 20, 4) and out.occupied.dtype == torch.bool
    assert out.depth_logits.shape == (1, 2, 12, 4, 7)
    assert 0 < int(out.occupied.sum()) < out.occupied.numel()
    # empty voxels carry no features
    assert out.features[0][:, ~out.occupied[0]].abs().max() == 0
    assert out.features[0][:, out.occupied[0]].abs().sum(0).min() > 0


def test_forward_backward_reaches_every_trainable_parameter():
    torch.manual_seed(1)
    branch = ImageBranch(small_config()).train()
    out = branch(torch.rand(1, 2, 3, H, W), camera_rig())
    (out.features.square().mean()).backward()  # through the view transform only
    for name, p in branch.named_parameters():
        assert p.grad is not None, name
    assert branch.backbone.conv1.weight.grad.abs().sum() > 0
    assert branch.backbone.layer4[1].conv2.weight.grad.abs().sum() > 0
    assert branch.depth_net[0].weight.grad.abs().sum() > 0


def test_frozen_stages_get_no_gradient():
    branch = ImageBranch(small_config(frozen_stages=1)).train()
    out = branch(torch.rand(1, 2, 3, H, W), camera_rig())
    out.features.sum().backward()
    assert branch.backbone.conv1.weight.grad is None and branch.backbone.layer1[0].conv1.weight.grad is None
    assert branch.backbone.layer2[0].conv1.weight.grad is not None


def frustum_planes(M: np.ndarray, cfg: ImageBranchConfig) -> np.ndarray:
    """(6, 4) rows a with ``a . (x, y, z, 1) >= 0`` inside the hull of one camera's frustum points."""
    hf, wf = cfg.feature_hw
    su, sv = W / wf, H / hf
    u_lo, u_hi, v_lo, v_hi = su / 2, W - su / 2, sv / 2, H - sv / 2
    d_lo, d_hi = cfg.depth_min, cfg.depth_max
    ud, vd, d = M[0], M[1], M[2]
    one = np.array([0.0, 0.0, 0.0, 1.0])
    return np.stack([d - d_lo * one, d_hi * one - d, ud - u_lo * d, u_hi * d - ud, vd - v_lo * d, v_hi * d - vd])


def test_occupied_voxels_lie_inside_the_camera_frusta(branch_and_output):
    cfg, _, _, M, out = branch_and_output
    grid = cfg.grid
    lo, size = grid.lower, grid.size
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    offsets = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
    corners = lo + (idx[:, None, :] + offsets[None]) * size  # (V, 8, 3)
    corners_h = np.concatenate([corners, np.ones(corners.shape[:2] + (1,))], -1)
    # a voxel can meet a (convex) frustum only if no frustum plane has all 8 corners on its outside
    may_meet = np.zeros(len(idx), dtype=bool)
    for n in range(M.shape[1]):
        values = corners_h @ frustum_planes(M[0, n].double().numpy(), cfg).T  # (V, 8, 6)
        may_meet |= (values.max(axis=1) >= -1e-4).all(axis=1)
    occupied = out.occupied[0].numpy().reshape(-1)
    assert occupied.sum() > 20 and (~may_meet).sum() > occupied.size // 4  # the check can tell them apart
    assert not (occupied & ~may_meet).any()
    # and exactly the voxels an independent numpy lift of the feature-pixel centres reaches
    hf, wf = cfg.feature_hw
    u = (np.arange(wf) + 0.5) * W / wf
    v = (np.arange(hf) + 0.5) * H / hf
    d = cfg.depth_bins().double().numpy()
    dd, vv, uu = np.meshgrid(d, v, u, indexing="ij")
    pix = np.stack([uu * dd, vv * dd, dd, np.ones_like(dd)], -1).reshape(-1, 4)
    expected = np.zeros(grid.shape, dtype=bool)
    for n in range(M.shape[1]):
        pts = (np.linalg.inv(M[0, n].double().numpy()) @ pix.T).T[:, :3]
        cells = grid.world_to_index(pts)
        cells = cells[grid.contains_index(cells)]
        expected[cells[:, 0], cells[:, 1], cells[:, 2]] = True
    assert np.array_equal(out.occupied[0].numpy(), expected)


def test_merge_levels_pools_finer_and_upsamples_coarser_maps():
    fine = torch.arange(16.0).view(1, 1, 4, 4)  # 2 x 2 blocks average to 2.5, 4.5, 10.5, 12.5
    same = torch.full((1, 2, 2, 2), 7.0)
    coarse = torch.full((1, 1, 1, 1), 3.0)
    out = merge_levels([fine, same, coarse], (2, 2))
    assert out.shape == (1, 4, 2, 2)
    assert out[0, 0].tolist() == [[2.5, 4.5], [10.5, 12.5]]
    assert (out[0, 1:3] == 7.0).all() and (out[0, 3] == 3.0).all()


def test_images_are_imagenet_normalised():
    branch = ImageBranch(small_config()).eval()
    seen = {}
    branch.backbone.register_forward_pre_hook(lambda mod, args: seen.setdefault("x", args[0]))
    images = torch.rand(1, 2, 3, H, W)
    with torch.no_grad():
        branch(images, camera_rig())
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    torch.testing.assert_close(seen["x"], (images[0] - mean) / std)


def test_backbone_weights_load_and_bad_files_raise(tmp_path):
    donor = ResNet(18)
    state = {k: torch.randn_like(v) if v.is_floating_point() else v for k, v in donor.state_dict().items()}
    path = tmp_path / "r18.pth"
    torch.save(state, path)
    branch = ImageBranch(small_config(backbone_weights=str(path)))
    torch.testing.assert_close(branch.backbone.layer3[0].conv1.weight, state["layer3.0.conv1.weight"])
    with pytest.raises(DataError, match="no such checkpoint"):
        branch.load_backbone_weights(str(tmp_path / "missing.pth"))
    torch.save(ResNet(50).state_dict(), tmp_path / "r50.pth")
    with pytest.raises(DataError, match="r50.pth"):
        branch.load_backbone_weights(str(tmp_path / "r50.pth"))


def test_bad_inputs_and_configs_raise():
    branch = ImageBranch(small_config())
    with pytest.raises(ValueError, match="image_size"):
        branch(torch.rand(1, 2, 3, 32, 112), camera_rig())
    with pytest.raises(ValueError, match="lidar_to_image"):
        branch(torch.rand(1, 2, 3, H, W), camera_rig()[:, :1])
    with pytest.raises(ValueError, match="multiples"):
        small_config(image_size=(60, 112))
    with pytest.raises(ValueError, match="whole number"):
        small_config(voxel_size=(0.3, 1.0, 1.0))


def test_depth_targets_use_the_branch_geometry():
    cfg = small_config()
    branch = ImageBranch(cfg)
    M = camera_rig()
    # a point straight ahead of camera 0 at 5 m (its centre is at (0.3, 0.2, 0.7)): principal point
    # (56, 32) -> feature pixel (2, 3), nearest bin centre 5 m -> index 4
    targets = branch.depth_targets([torch.tensor([[0.3, 5.2, 0.7]])], M)
    assert targets.shape == (1, 2, 4, 7)
    assert targets[0, 0, 2, 3] == 4 and int((targets >= 0).sum()) == 1


def test_presets():
    tiny = tiny_image_branch()
    assert tiny.grid.shape == (100, 100, 8) and tiny.feature_hw == (9, 16) and tiny.num_depth_bins == 50
    paper = paper_image_branch()
    assert paper.grid.shape == (128, 128, 16) and paper.feature_hw == (56, 100) and paper.num_depth_bins == 119
    assert tiny_image_branch(context_channels=16).context_channels == 16


def test_paper_config_constructs_with_the_expected_parameter_count():
    cfg = paper_image_branch()
    branch = ImageBranch(cfg)
    n, d = cfg.neck_channels, cfg.num_depth_bins
    fpn = (1024 * n + n) + (2048 * n + n) + 2 * (n * n * 9 + n)  # laterals of C4, C5; two 3x3 outputs
    depth_net = (2 * n) * 256 * 9 + 2 * 256 + 256 * (d + 64) + (d + 64)  # 3x3 (no bias), BN, 1x1
    assert count_parameters(branch.backbone) == 42_500_160  # torchvision's ResNet-101 without fc
    assert count_parameters(branch) == 42_500_160 + fpn + depth_net
    # frozen_stages=1: the stem and layer1 (ResNet-101: 9,408 + 128 + 215,808) are not trained
    assert count_parameters(branch, trainable_only=True) == count_parameters(branch) - (9408 + 128 + 215_808)
