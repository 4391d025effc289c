"""Orientation bins: normalisation, canonical directions, hard labels, gradients."""

import math

import pytest
import torch

from nbf.body import load_template
from nbf.nbv import NeuralBodyVolume, OrientationConfig
from nbf.nbv import orientation as O
from nbf.nbv.limbs import LIMB_JOINTS, LIMB_NAMES, limb_directions

CANONICAL_PAPER = {  # direction (camera frame) → its bin for O = 4 (bins at 0°, 90°, ... on y–z)
    (0.0, 1.0, 0.0): 0, (0.0, 0.0, 1.0): 1, (0.0, -1.0, 0.0): 2, (0.0, 0.0, -1.0): 3,
}
CANONICAL_DEPTH = {  # by the signed depth component: toward the camera 0, 1; away 2, 3
    (0.0, 0.0, -1.0): 0, (0.0, 0.9, -0.1): 1, (1.0, 0.0, -0.05): 1, (0.0, -0.9, 0.1): 2,
    (0.0, 0.6, 0.8): 3,
}
CANONICAL_RELEASE = {  # by depth component: across 0, away 1, toward the camera 2
    (1.0, 0.0, 0.0): 0, (0.0, 1.0, 0.0): 0, (0.0, 0.6, 0.8): 1, (0.0, 0.0, -1.0): 2,
}


def _random_dirs(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 9, 3, generator=g), dim=-1)


@pytest.mark.parametrize("config", [OrientationConfig(), OrientationConfig(num_bins=2),
                                    OrientationConfig(num_bins=1),
                                    OrientationConfig(scheme="paper"),
                                    OrientationConfig(scheme="paper", num_bins=8),
                                    OrientationConfig(scheme="paper", num_bins=1),
                                    OrientationConfig(scheme="release", num_bins=3)])
def test_weights_sum_to_one_and_labels_are_the_argmax(config):
    d = _random_dirs(64)
    w = O.limb_orientation_weights(d, config)
    assert w.shape == (64, 9, config.num_bins) and (w >= 0).all()
    # float32 softmax / sigmoid sums: rounding of a few ulps
    assert torch.allclose(w.sum(-1), torch.ones(64, 9), atol=1e-6)
    lab = O.limb_orientation_labels(d, config)
    if config.scheme == "paper":
        assert torch.equal(lab, w.argmax(-1))
    else:  # the soft depth bins agree with the hard thresholds away from them
        clear = (d[..., 2].abs() - O.RELEASE_THRESHOLD).abs() > 0.1
        if config.scheme == "depth":
            clear &= d[..., 2].abs() > 0.1
        assert torch.equal(lab[clear], w.argmax(-1)[clear])


def test_canonical_directions_pick_their_bin():
    cfg = OrientationConfig(scheme="paper")
    for direction, expected in CANONICAL_PAPER.items():
        d = torch.tensor(direction).expand(1, 9, 3)
        w = O.limb_orientation_weights(d, cfg)
        assert (w.argmax(-1) == expected).all()
        assert (O.limb_orientation_labels(d, cfg) == expected).all()
        # the default kappa: on a bin, each neighbour gets e^-2 of the own bin's weight
        neighbour = (expected + 1) % 4
        assert torch.allclose(w[0, 0, neighbour] / w[0, 0, expected], torch.tensor(math.exp(-2.0)))
    rel = OrientationConfig(scheme="release", num_bins=3)
    for direction, expected in CANONICAL_RELEASE.items():
        d = torch.tensor(direction).expand(1, 9, 3)
        assert (O.limb_orientation_weights(d, rel).argmax(-1) == expected).all()
        assert (O.limb_orientation_labels(d, rel) == expected).all()
    dep = OrientationConfig()
    for direction, expected in CANONICAL_DEPTH.items():
        d = torch.nn.functional.normalize(torch.tensor(direction), dim=0).expand(1, 9, 3)
        assert (O.limb_orientation_weights(d, dep).argmax(-1) == expected).all()
        assert (O.limb_orientation_labels(d, dep) == expected).all()


def test_depth_bins_change_when_a_limb_is_mirrored_in_depth():
    """The point of the depth scheme: p → −p moves every limb off the image plane to another
    bin (the paper's bins keep most of them: a limb mostly along ±y keeps its argmax)."""
    d = _random_dirs(256, seed=4)
    mirrored = d * torch.tensor([1.0, 1.0, -1.0])
    off_plane = d[..., 2].abs() > 0.01
    dep, pap = OrientationConfig(), OrientationConfig(scheme="paper")
    same = O.limb_orientation_labels(d, dep) == O.limb_orientation_labels(mirrored, dep)
    assert not same[off_plane].any()
    kept = (O.limb_orientation_labels(d, pap) == O.limb_orientation_labels(mirrored, pap))
    assert kept[off_plane].double().mean() > 0.3  # about half of random directions
    # soft weights: 15° out of the image plane, the mirrored limb shares < 1 % of its weight
    # with the original (sigmoid at 0.26 / 0.05 = 5.2: 0.6 %)
    t = math.radians(15.0)
    up = torch.tensor([[0.0, math.cos(t), math.sin(t)]])
    w, wm = (O.limb_orientation_weights(x, dep) for x in (up, up * torch.tensor([1, 1, -1])))
    assert (w * wm).sum() < 0.01

def test_a_limb_along_the_image_x_axis_ties_all_paper_bins():
    w = O.paper_weights(torch.tensor([1.0, 0.0, 0.0]), 4, 2.0)
    assert torch.allclose(w, torch.full((4,), 0.25))


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="scheme"):
        OrientationConfig(scheme="nope")
    with pytest.raises(ValueError, match="3 bins"):
        OrientationConfig(scheme="release", num_bins=4)
    with pytest.raises(ValueError, match="depth scheme has 1, 2, 4 bins"):
        OrientationConfig(num_bins=3)


def test_limb_directions_from_joints():
    joints = torch.zeros(1, 24, 3)
    joints[0, 16] = torch.tensor([0.2, 0.0, 3.0])   # left shoulder
    joints[0, 18] = torch.tensor([0.2, 0.3, 3.0])   # left elbow straight below it (y down)
    joints[0, 1], joints[0, 2] = torch.tensor([0.1, 0.5, 3]), torch.tensor([-0.1, 0.5, 3])
    joints[0, 12] = torch.tensor([0.0, -0.1, 3.0])  # neck above the hips
    d = limb_directions(joints)
    assert torch.allclose(d[0, LIMB_NAMES.index("left_upper_arm")], torch.tensor([0.0, 1.0, 0.0]))
    assert torch.allclose(d[0, LIMB_NAMES.index("torso")], torch.tensor([0.0, -1.0, 0.0]))
    assert len(LIMB_JOINTS) == 9


@pytest.mark.parametrize("scheme,bins", [("depth", 4), ("paper", 4), ("release", 3)])
def test_orientation_weights_are_differentiable_in_pose(scheme, bins):
    nbv = NeuralBodyVolume.from_body_model(load_template(), num_kernels=200,
                                           orientation=OrientationConfig(scheme=scheme,
                                                                         num_bins=bins))
    # a pose whose limbs point partly in depth so that no sigmoid is saturated
    pose = torch.full((1, 69), 0.3, requires_grad=True)
    go = torch.tensor([[0.2, 0.9, 0.1]], requires_grad=True)
    out = nbv(global_orient=go, body_pose=pose)
    target = torch.rand(out.orientation_weights.shape, generator=torch.Generator().manual_seed(0))
    (out.orientation_weights * target).sum().backward()
    assert torch.isfinite(pose.grad).all() and pose.grad.abs().max() > 1e-4
    assert go.grad.abs().max() > 1e-4
