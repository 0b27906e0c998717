"""3D Gaussians: rotations, covariances and the EWA projection, against closed forms and autograd Jacobians."""

from __future__ import annotations

import math

import pytest
import torch

from tacocc.ops.gaussians import ALPHA_MIN, covariance_3d, project_gaussians, quaternion_to_rotation

F64 = torch.float64


def _camera(f=100.0, cx=40.0, cy=30.0, R=None, t=(0.0, 0.0, 0.0)):
    """(4, 4) lidar -> image for intrinsics (f, cx, cy) and extrinsics x_cam = R x + t."""
    K = torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]], dtype=F64)
    E = torch.eye(4, dtype=F64)
    E[:3, :3] = torch.eye(3, dtype=F64) if R is None else R
    E[:3, 3] = torch.tensor(t, dtype=F64)
    V = torch.eye(4, dtype=F64)
    V[:3, :3] = K
    return V @ E


def test_quaternions_give_rotations():
    assert torch.allclose(quaternion_to_rotation(torch.tensor([2.0, 0, 0, 0])), torch.eye(3))
    c = math.cos(math.pi / 4)
    rz = quaternion_to_rotation(torch.tensor([c, 0, 0, c], dtype=F64))  # 90 degrees about z: x -> y
    assert torch.allclose(rz @ torch.tensor([1.0, 0, 0], dtype=F64), torch.tensor([0.0, 1, 0], dtype=F64))
    q = torch.randn(50, 4, dtype=F64, generator=torch.Generator().manual_seed(0))
    R = quaternion_to_rotation(q)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=F64).expand(50, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(50, dtype=F64))
    assert torch.allclose(quaternion_to_rotation(3.0 * q), R)  # the norm does not matter
    with pytest.raises(ValueError, match="quats"):
        quaternion_to_rotation(torch.ones(3))


def test_covariance_is_r_s2_rt():
    c = math.cos(math.pi / 4)
    cov = covariance_3d(torch.tensor([[2.0, 1.0, 0.5]], dtype=F64), torch.tensor([[c, 0, 0, c]], dtype=F64))[0]
    # rotated 90 degrees about z, the x spread (2 m) lies along y, the y spread along x
    assert torch.allclose(cov, torch.diag(torch.tensor([1.0, 4.0, 0.25], dtype=F64)), atol=1e-12)
    g = torch.Generator().manual_seed(1)
    s, q = torch.rand(20, 3, dtype=F64, generator=g) + 0.1, torch.randn(20, 4, dtype=F64, generator=g)
    cov = covariance_3d(s, q)
    assert torch.allclose(cov, cov.transpose(1, 2)) and (torch.linalg.eigvalsh(cov) > 0).all()
    assert torch.allclose(torch.linalg.eigvalsh(cov), (s * s).sort(1).values, atol=1e-10)


def test_isotropic_gaussian_on_the_axis_projects_in_closed_form():
    f, d, s, op = 100.0, 10.0, 0.2, 0.8
    proj = project_gaussians(
        torch.tensor([[0.0, 0.0, d]], dtype=F64),
        (s * s * torch.eye(3, dtype=F64))[None],
        torch.tensor([op], dtype=F64),
        _camera(f)[None],
        (60, 80),
    )
    var = (f * s / d) ** 2 + 0.3  # EWA footprint plus gsplat's eps2d low-pass
    assert torch.allclose(proj.means2d[0, 0], torch.tensor([40.0, 30.0], dtype=F64))
    assert torch.allclose(proj.depths, torch.tensor([[d]], dtype=F64))
    assert torch.allclose(proj.conics[0, 0], torch.tensor([1 / var, 0.0, 1 / var], dtype=F64))
    r = math.ceil(math.sqrt(2 * math.log(op / ALPHA_MIN) * var))
    assert proj.radii[0, 0].tolist() == [r, r]


def test_ewa_covariance_matches_the_autograd_jacobian_of_the_projection():
    g = torch.Generator().manual_seed(2)
    A = torch.linalg.qr(torch.randn(3, 3, dtype=F64, generator=g))[0]
    A = A * torch.sign(torch.linalg.det(A))
    M = _camera(f=120.0, cx=64.0, cy=36.0, R=A, t=(0.3, -0.2, 8.0))
    means = torch.randn(6, 3, dtype=F64, generator=g)
    cov = covariance_3d(
        torch.rand(6, 3, dtype=F64, generator=g) * 0.3 + 0.05, torch.randn(6, 4, dtype=F64, generator=g)
    )
    proj = project_gaussians(means, cov, torch.full((6,), 0.9, dtype=F64), M[None], (72, 128), eps2d=0.0)

    def uv(x):
        p = M[:3, :3] @ x + M[:3, 3]
        return p[:2] / p[2]

    for i in range(6):
        if not proj.visible[0, i]:
            continue
        J = torch.autograd.functional.jacobian(uv, means[i])
        cov2d = J @ cov[i] @ J.T
        assert torch.allclose(proj.means2d[0, i], uv(means[i]))
        inverse = torch.stack([cov2d[1, 1], -cov2d[0, 1], cov2d[0, 0]]) / torch.linalg.det(cov2d)
        assert torch.allclose(proj.conics[0, i], inverse)
    assert proj.visible.sum() >= 4


def test_culling_behind_off_image_and_transparent():
    cov = (0.04 * torch.eye(3, dtype=F64)).expand(4, 3, 3)
    means = torch.tensor([[0, 0, 10.0], [0, 0, -5.0], [50.0, 0, 10.0], [0, 0, 10.0]], dtype=F64)
    op = torch.tensor([0.5, 0.5, 0.5, 0.5 * ALPHA_MIN], dtype=F64)
    proj = project_gaussians(means, cov, op, _camera()[None], (60, 80))
    assert proj.visible[0].tolist() == [True, False, False, False]
    assert (proj.radii[0, 1:] == 0).all()
    # with no cut-off the footprint covers the image from anywhere on it
    wide = project_gaussians(means[:1], cov[:1], op[:1], _camera()[None], (60, 80), alpha_min=0.0)
    assert (wide.radii >= 80).all()


def test_bad_shapes_are_errors():
    with pytest.raises(ValueError, match="means"):
        project_gaussians(torch.zeros(3, 3), torch.zeros(2, 3, 3), torch.zeros(3), torch.eye(4)[None], (4, 4))
    with pytest.raises(ValueError, match="lidar_to_image"):
        project_gaussians(torch.zeros(3, 3), torch.zeros(3, 3, 3), torch.zeros(3), torch.eye(4), (4, 4))
