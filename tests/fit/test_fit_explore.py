"""The explore phase (a step's own lr and depth-anchor weight for the first part of each stage)
and the robust depth anchor (``depth_anchor_sigma``)."""

import math

import pytest
import torch
import torch.nn.functional as F

from nbf.body import load_template
from nbf.body.rotations import axis_angle_to_matrix, matrix_to_rot6d
from nbf.fit import FitConfig, Fitter, Stage
from nbf.nbv import NeuralBodyVolume

pytestmark = pytest.mark.usefixtures("one_thread")
STAGES = (Stage(3, ("global_orient", "transl")), Stage(5, ("global_orient", "body_pose")))


@pytest.fixture(scope="module")
def small():
    bm = load_template()
    nbv = NeuralBodyVolume.from_body_model(bm, num_kernels=200)
    g = torch.Generator().manual_seed(3)
    bank = F.normalize(torch.randn(200, nbv.num_orientations, 8, generator=g), dim=-1)
    bg = F.normalize(torch.randn(8, generator=g), dim=0)
    go = axis_angle_to_matrix(torch.tensor([[math.pi, 0.0, 0.0]])).repeat(2, 1, 1)
    bp = axis_angle_to_matrix(0.3 * torch.randn(2, 23, 3, generator=g))
    tr = torch.tensor([[0.0, 0.2, 5.0]]).repeat(2, 1)
    K = torch.tensor([[100.0, 100.0, 19.5, 19.5]]).repeat(2, 1)
    feats = F.normalize(torch.randn(2, 8, 40, 40, generator=g), dim=1)
    return dict(nbv=nbv, bank=bank, bg=bg, go=go, bp=bp, tr=tr, K=K, feats=feats)


def test_a_whole_explore_phase_steps_as_its_own_lr_and_anchor(small):
    """Exploring every step moves the parameters exactly as a fit whose lr and depth anchor are
    the explore phase's; only the trace (scored with the config's anchor) differs."""
    sc = small
    run = lambda cfg: Fitter(sc["nbv"], sc["bank"], sc["bg"], cfg).fit(  # noqa: E731
        sc["feats"], sc["K"], sc["go"], sc["bp"], None, sc["tr"])
    base = dict(stages=STAGES, flip_check=False, keep_best=False, cuda_graph=False)
    explored = run(FitConfig(**base, explore_fraction=1.0, explore_lr=0.01,
                             explore_depth_anchor=0.2, depth_anchor_weight=1.0))
    plain = run(FitConfig(**base, lr=0.01, depth_anchor_weight=0.2))
    # the same float32 operations on the same values: equal up to rounding
    assert torch.allclose(matrix_to_rot6d(explored.body_pose), matrix_to_rot6d(plain.body_pose),
                          atol=1e-5)
    assert torch.allclose(explored.transl, plain.transl, atol=1e-5)
    moved = (matrix_to_rot6d(plain.body_pose) - matrix_to_rot6d(sc["bp"])).abs().max()
    assert moved > 0.02  # 5 steps of lr 0.01 on the body pose
    # from the second step on the limbs have moved, so the config's anchor (1.0) scores higher
    assert (explored.loss_trace[4:] > plain.loss_trace[4:]).all()


def test_the_robust_depth_anchor_saturates_at_sigma_squared(small):
    sc = small
    nbv = sc["nbv"]
    g = torch.Generator().manual_seed(4)
    moved = axis_angle_to_matrix(0.6 * torch.randn(2, 23, 3, generator=g))
    with torch.no_grad():
        z0 = nbv(global_orient=sc["go"], body_pose=sc["bp"], transl=sc["tr"]).limb_directions[..., 2]
        z = nbv(global_orient=sc["go"], body_pose=moved, transl=sc["tr"]).limb_directions[..., 2]
    args = (matrix_to_rot6d(sc["go"]), matrix_to_rot6d(moved), sc["tr"], torch.zeros(2, 10),
            sc["feats"].permute(0, 2, 3, 1).contiguous(), torch.zeros(2, 40, 40), sc["K"])
    anchor = (matrix_to_rot6d(sc["go"]), matrix_to_rot6d(sc["bp"]), z0)
    loss = lambda **kw: Fitter(nbv, sc["bank"], sc["bg"], FitConfig(**kw)).objective(  # noqa: E731
        *args, anchor=anchor)[0]
    free = loss(depth_anchor_weight=0.0)
    d2 = (z - z0) ** 2
    assert d2.max() > 0.1  # some limb turned well past sigma in depth
    for sigma in (0.05, 0.3):
        by_hand = (sigma ** 2 * d2 / (sigma ** 2 + d2)).sum(-1)
        term = loss(depth_anchor_weight=1.0, depth_anchor_sigma=sigma) - free
        # a difference of two float32 totals of about 16 (the angle limits of a random pose)
        assert torch.allclose(term, by_hand, atol=1e-4)
        assert (term <= 9 * sigma ** 2 + 1e-6).all()
    # a sigma far above every change is the quadratic anchor (d² ≤ 4: the relative gap
    # d²/σ² ≤ 4e-6; the totals are about 16 here, so float32 differences carry ~1e-5)
    quad = loss(depth_anchor_weight=1.0) - free
    assert torch.allclose(loss(depth_anchor_weight=1.0, depth_anchor_sigma=1000.0) - free, quad,
                          atol=1e-4)
    assert torch.allclose(quad, d2.sum(-1), atol=1e-4)
