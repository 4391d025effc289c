"""Rotation conventions of nbf.body.rotations."""

import math

import pytest
import torch

from nbf.body import rotations as R

# float64 throughout: these are identities, 1e-10 leaves room only for rounding
TOL = 1e-10


def _random_axis_angle(n, max_angle=math.pi * 0.95, seed=0):
    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, 1, generator=g, dtype=torch.float64) * max_angle
    return axis * angle


def test_axis_angle_matrix_is_a_rotation_and_round_trips():
    aa = _random_axis_angle(256)
    M = R.axis_angle_to_matrix(aa)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(M @ M.transpose(-1, -2), eye.expand_as(M), atol=TOL)
    assert torch.allclose(torch.linalg.det(M), torch.ones(256, dtype=torch.float64), atol=TOL)
    assert torch.allclose(R.matrix_to_axis_angle(M), aa, atol=1e-8)


def test_axis_angle_matches_the_closed_form_about_z():
    theta = 0.7
    M = R.axis_angle_to_matrix(torch.tensor([0.0, 0.0, theta], dtype=torch.float64))
    c, s = math.cos(theta), math.sin(theta)
    expected = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(M, expected, atol=TOL)


def test_small_angles_are_accurate_and_have_finite_gradients():
    aa = torch.tensor([[0.0, 0.0, 0.0], [1e-6, -2e-6, 3e-7]], dtype=torch.float64,
                      requires_grad=True)
    M = R.axis_angle_to_matrix(aa)
    # to first order R = I + [aa]x
    expected = torch.eye(3, dtype=torch.float64) + R.skew(aa.detach())
    assert torch.allclose(M, expected, atol=1e-11)
    M.sum().backward()
    assert torch.isfinite(aa.grad).all()
    assert torch.autograd.gradcheck(R.axis_angle_to_matrix, (aa.detach()[:1].requires_grad_(),))


def test_rot6d_is_the_first_two_columns_and_round_trips():
    M = R.axis_angle_to_matrix(_random_axis_angle(64, seed=1))
    r6 = R.matrix_to_rot6d(M)
    assert torch.equal(r6[:, :3], M[:, :, 0]) and torch.equal(r6[:, 3:], M[:, :, 1])
    assert torch.allclose(R.rot6d_to_matrix(r6), M, atol=TOL)
    # Gram–Schmidt repairs a perturbed 6D vector into a rotation
    noisy = R.rot6d_to_matrix(r6 + 0.1)
    assert torch.allclose(torch.linalg.det(noisy), torch.ones(64, dtype=torch.float64), atol=TOL)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="end in 3"):
        R.axis_angle_to_matrix(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="end in 6"):
        R.rot6d_to_matrix(torch.zeros(2, 5))
