"""Pose metrics against hand-computed cases: Procrustes, MPJPE, PCKh, both protocols."""

import math

import numpy as np
import pytest
import torch

from nbf.body.rotations import axis_angle_to_matrix
from nbf.eval import (evaluate_joints, facing_spread_deg, pckh, procrustes_align,
                      procrustes_rotation_deg)
from nbf.metrics import LSP_HEAD_TOP, LSP_HIPS, LSP_NECK


def _skeleton(B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, 14, 3, generator=g, dtype=torch.float64) * 0.3


def test_procrustes_recovers_a_known_similarity():
    x = _skeleton()
    R = axis_angle_to_matrix(torch.tensor([[0.3, -1.2, 0.5], [2.0, 0.1, 0.0], [0.0, 0.0, 3.0]],
                                          dtype=torch.float64))
    s = torch.tensor([0.5, 1.0, 2.5], dtype=torch.float64)
    t = torch.tensor([[1.0, 2.0, 3.0], [-1.0, 0.0, 0.5], [0.0, 0.0, 10.0]], dtype=torch.float64)
    y = s[:, None, None] * x @ R.transpose(1, 2) + t[:, None]
    aligned = procrustes_align(x, y)
    # float64 SVD of a well-conditioned 3 x 3 covariance: exact to ~1e-12
    assert torch.allclose(aligned, y, atol=1e-10)


def test_procrustes_rotation_is_the_angle_of_the_applied_turn():
    # x is y turned by a known angle about a known axis, then scaled, moved and jittered
    y = _skeleton(4, seed=1)
    angles = torch.tensor([0.0, 30.0, 100.0, 179.0], dtype=torch.float64)
    axes = torch.nn.functional.normalize(torch.tensor(
        [[0.0, 0.0, 1.0], [1.0, 2.0, -0.5], [0.0, 1.0, 0.0], [-1.0, 0.3, 0.2]],
        dtype=torch.float64), dim=1)
    R = axis_angle_to_matrix(axes * torch.deg2rad(angles)[:, None])
    x = 1.7 * y @ R.transpose(1, 2) + torch.tensor([0.4, -2.0, 9.0], dtype=torch.float64)
    got = procrustes_rotation_deg(x, y)
    # exact data: float64 SVD, arccos loses precision only near 0° (sqrt of ~1e-16 → ~1e-6°)
    assert torch.allclose(got, angles, atol=1e-5)
    noisy = x + 0.002 * torch.randn(x.shape, generator=torch.Generator().manual_seed(2),
                                    dtype=torch.float64)
    # 2 mm of noise on a ~0.5 m skeleton turns the best fit by a fraction of a degree
    assert torch.allclose(procrustes_rotation_deg(noisy, y), angles, atol=1.0)


def test_facing_spread_by_hand():
    def turned(deg):  # bodies turned about the camera's vertical axis
        return axis_angle_to_matrix(torch.tensor([[0.0, math.radians(d), 0.0] for d in deg]))

    # one direction for all: no spread (float32 rotations, hence the 1e-3 degrees)
    assert facing_spread_deg(turned([40.0] * 5)) == pytest.approx(0.0, abs=1e-3)
    # ±30° about any common direction: mean resultant length cos 30°, so the circular
    # standard deviation is sqrt(-2 ln cos 30°) radians (30.7°)
    want = math.degrees(math.sqrt(-2 * math.log(math.cos(math.radians(30)))))
    assert facing_spread_deg(turned([-30.0, 30.0])) == pytest.approx(want, rel=1e-5)
    assert facing_spread_deg(turned([150.0, 210.0])) == pytest.approx(want, rel=1e-5)


def test_procrustes_never_reflects():
    x = _skeleton(1)
    y = x * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)  # a mirror image
    err = (procrustes_align(x, y) - y).norm(dim=-1).mean()
    assert err > 1e-3  # a reflection would fit exactly; a rotation cannot


def test_mpjpe_by_hand_standard_protocol():
    gt = _skeleton(2)
    pred = gt.clone()
    pred[0, 0] += torch.tensor([0.03, 0.04, 0.0], dtype=torch.float64)  # 50 mm on one joint
    hips = list(LSP_HIPS)
    pred[1] += 0.2  # a pure translation: rooting removes it
    m = evaluate_joints(pred, gt)
    # sample 0: the moved joint is no hip, so the roots agree: 50 mm / 14 joints
    assert m.per_sample_mpjpe[0].item() == pytest.approx(50.0 / 14, rel=1e-9)
    assert m.per_sample_mpjpe[1].item() == pytest.approx(0.0, abs=1e-9)
    assert m.mpjpe == pytest.approx(50.0 / 28, rel=1e-9)
    assert 0 not in hips


def test_release_protocol_pools_visible_pairs_and_roots_gt_at_its_pelvis():
    gt = _skeleton(2)
    pred = gt.clone()
    pred[0, 5] += torch.tensor([0.0, 0.1, 0.0], dtype=torch.float64)  # 100 mm, visible
    pred[1, 6] += torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64)  # 300 mm, invisible
    vis = torch.ones(2, 14, dtype=torch.bool)
    vis[1, 6] = False
    vis[1, 7:] = False  # sample 1 keeps 6 visible joints
    gt_pelvis = gt[:, list(LSP_HIPS)].mean(1) + torch.tensor([0.0, 0.02, 0.0], dtype=torch.float64)
    m = evaluate_joints(pred, gt, protocol="release", visible=vis, target_pelvis=gt_pelvis)
    # the truth's root sits 20 mm below its mid-hip (+y), so every rooted truth joint moves
    # 20 mm up against the prediction (rooted at its unmoved mid-hip): 20 mm everywhere, and
    # 100 + 20 mm at joint (0, 5), moved 100 mm along +y
    e0 = np.full(14, 20.0)
    e0[5] = 120.0
    e1 = np.full(6, 20.0)
    expected = (e0.sum() + e1.sum()) / 20
    assert m.mpjpe == pytest.approx(expected, rel=1e-9)
    assert m.num_joints == 20
    # the standard protocol counts the invisible 300 mm error and roots both at the mid-hip
    std = evaluate_joints(pred, gt, visible=vis)
    assert std.mpjpe == pytest.approx((100.0 / 14 + 300.0 / 14) / 2, rel=1e-9)


def test_pckh_on_a_constructed_case():
    gt = torch.zeros(1, 14, 2)
    gt[0, LSP_NECK] = torch.tensor([0.0, 0.0])
    gt[0, LSP_HEAD_TOP] = torch.tensor([0.0, -20.0])  # head segment 20 px: threshold 10 px
    pred = gt.clone()
    pred[0, 0] += torch.tensor([9.9, 0.0])  # correct
    pred[0, 1] += torch.tensor([6.0, 8.0])  # exactly 10: not below, wrong
    pred[0, 2] += torch.tensor([0.0, 30.0])  # wrong
    ok = pckh(pred, gt)
    assert ok[0, 0] and not ok[0, 1] and not ok[0, 2]
    assert int(ok.sum()) == 12


def test_pa_mpjpe_is_zero_for_a_similar_prediction_and_metrics_ignore_translation():
    gt = _skeleton(4, seed=3)
    R = axis_angle_to_matrix(torch.tensor([[0.0, math.pi / 3, 0.0]], dtype=torch.float64))
    pred = 1.3 * gt @ R.transpose(1, 2) + 5.0
    m = evaluate_joints(pred, gt)
    assert m.pa_mpjpe == pytest.approx(0.0, abs=1e-7)
    assert m.mpjpe > 10.0


def test_bad_arguments_are_refused():
    gt = _skeleton(2)
    with pytest.raises(ValueError, match="protocol"):
        evaluate_joints(gt, gt, protocol="paper")
    with pytest.raises(ValueError, match="visible"):
        evaluate_joints(gt, gt, protocol="release")
    with pytest.raises(ValueError, match="LSP-14"):
        evaluate_joints(gt[:, :13], gt[:, :13])
