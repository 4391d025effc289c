"""Does the fit's objective see depth? A limb mirrored in depth against the same turn in the
image plane, scored on oracle features.

The scene is the shipped geometry: the template's 858-kernel NBV about 35 m from a camera of
f = 1250 px on an 80 × 80 feature map (f = 5000 at 320 px, stride 4), facing it, arms lowered.
One limb is tilted out of the image plane by ``TILT_DEG`` toward the camera (the truth). The
oracle features are what the renderer draws at the truth with a random unit bank (each pixel
the normalised expected feature Σ_o π_o Φ̂_o, the background feature off the body). From the
truth, the limb is then turned by 2 · TILT_DEG either about the camera's x axis through its
joint (its depth component changes sign: the mirror in depth, which the silhouette barely
shows) or about the camera's z axis (the same turn inside the image plane). The scores are the
fitter's robust likelihood (priors left out: they are not what tells depth apart).
"""

import math

import pytest
import torch
import torch.nn.functional as F

from nbf.body import load_template
from nbf.body.rotations import axis_angle_to_matrix
from nbf.fit.likelihood import background_score, likelihood
from nbf.nbv import NeuralBodyVolume, OrientationConfig
from nbf.nbv.limbs import LIMB_NAMES

S, D = 80, 32
TILT_DEG = 10.0
# SMPL joint whose rotation turns the limb, the limb, the in-plane direction that turns it
# away from the body (+1: counter-clockwise in the image)
LIMBS = ((18, "left_lower_arm", 1.0), (19, "right_lower_arm", -1.0), (4, "left_calf", 1.0),
         (16, "left_upper_arm", 1.0), (1, "left_thigh", 1.0))

pytestmark = pytest.mark.usefixtures("one_thread")


def _rot(axis, deg):
    return axis_angle_to_matrix(torch.tensor(axis, dtype=torch.float32)[None]
                                * math.radians(deg))[0]


def turn_segment(nbv, go, bp, tr, joint, R):
    """body_pose [1, 23, 3, 3] with everything below SMPL ``joint`` turned about it by the
    camera-frame rotation R: local R_j' = G_pᵀ R G_p R_j, G_p the parent's global rotation."""
    with torch.no_grad():
        out = nbv(global_orient=go, body_pose=bp, transl=tr)
    Gp = out.transforms[0, nbv.parents[joint], :3, :3]
    bp = bp.clone()
    bp[0, joint - 1] = Gp.T @ R @ Gp @ bp[0, joint - 1]
    return bp


def expected_render(nbv, out, bank, bg, K):
    """Unit oracle features [1, S, S, D]: the render's expected feature at the posed NBV."""
    N, O, Dd = bank.shape
    w = out.orientation_weights  # the blocks and the weights rendered in one call
    r = nbv.render(out, torch.cat([bank.reshape(1, N, O * Dd), w], dim=-1), K, (S, S))
    phi = F.normalize(r.features[..., :O * Dd].unflatten(-1, (O, Dd)), dim=-1, eps=1e-6)
    pi = r.features[..., O * Dd:]
    f = (pi[..., None] * phi).sum(-2) / (pi.sum(-1, keepdim=True) + 1e-6)
    m = r.weights.sum(-1, keepdim=True).clamp(0, 1)
    return F.normalize(m * F.normalize(f, dim=-1, eps=1e-6) + (1 - m) * bg, dim=-1)


def mirror_and_plane_costs(config: OrientationConfig, joint, limb, sign, tilt=TILT_DEG):
    """(loss rise of the depth mirror, of the in-plane turn) from the truth, and the limb's
    direction at the truth and mirrored [3] each."""
    nbv = NeuralBodyVolume.from_body_model(load_template(), orientation=config)
    g = torch.Generator().manual_seed(0)
    bank = F.normalize(torch.randn(nbv.num_kernels, nbv.num_orientations, D, generator=g),
                       dim=-1)
    bg = F.normalize(torch.randn(D, generator=g), dim=0)
    K = torch.tensor([[1250.0, 1250.0, 39.5, 39.5]])
    go = axis_angle_to_matrix(torch.tensor([[math.pi, 0.0, 0.0]]))  # upright, facing us
    aa = torch.zeros(1, 23, 3)
    aa[:, 15, 2], aa[:, 16, 2] = -1.2, 1.2  # arms lowered
    tr = torch.tensor([[0.0, 0.2, 35.0]])
    bp0 = axis_angle_to_matrix(aa)
    truth = turn_segment(nbv, go, bp0, tr, joint, _rot((1, 0, 0), -tilt))  # toward the camera
    mirror = turn_segment(nbv, go, truth, tr, joint, _rot((1, 0, 0), 2 * tilt))
    plane = turn_segment(nbv, go, truth, tr, joint, _rot((0, 0, 1), sign * 2 * tilt))
    li = LIMB_NAMES.index(limb)
    with torch.no_grad():
        obs = expected_render(nbv, nbv(global_orient=go, body_pose=truth, transl=tr), bank, bg, K)
        s_bg = background_score(bg, obs)
        loss, dirs = {}, {}
        for name, bp in (("truth", truth), ("mirror", mirror), ("plane", plane)):
            out = nbv(global_orient=go, body_pose=bp, transl=tr)
            loss[name] = float(likelihood(nbv, out, bank, obs, s_bg, K, robust=True).loss[0])
            dirs[name] = out.limb_directions[0, li]
    return (loss["mirror"] - loss["truth"], loss["plane"] - loss["truth"],
            dirs["truth"], dirs["mirror"])


def test_the_scene_mirrors_the_limb_in_depth():
    _, _, d, m = mirror_and_plane_costs(OrientationConfig(), *LIMBS[0])
    # the mirror flips the depth component and keeps the image-plane part (float32 posing)
    assert d[2] < -0.1 and torch.allclose(m, d * torch.tensor([1.0, 1.0, -1.0]), atol=2e-3)


def test_with_depth_bins_a_mirrored_forearm_costs_at_least_the_same_turn_in_the_plane():
    for joint, limb, sign in LIMBS[:2]:
        mirror, plane, _, _ = mirror_and_plane_costs(OrientationConfig(), joint, limb, sign)
        assert mirror >= plane > 0, (limb, mirror, plane)


def test_depth_bins_make_the_mirror_cost_several_times_what_the_paper_bins_make_it():
    """Under the robust likelihood a mirrored pixel can cost no more than a vacated one (either
    is explained by the background model), so for thick limbs a turn in the image plane, which
    also covers new pixels, stays a little dearer (measured at 10°: 0.87 to 1.09 of it with
    depth bins, 0.15 to 0.28 with the paper's); what the bins decide is the mirror's share."""
    for joint, limb, sign in LIMBS:
        depth_m, depth_p, _, _ = mirror_and_plane_costs(OrientationConfig(), joint, limb, sign)
        paper_m, paper_p, _, _ = mirror_and_plane_costs(OrientationConfig(scheme="paper"),
                                                        joint, limb, sign)
        assert depth_m / depth_p > 2.5 * paper_m / paper_p, (limb, depth_m, depth_p, paper_m,
                                                             paper_p)


def test_the_depth_anchor_adds_its_weight_times_the_limbs_depth_change():
    from nbf.body.rotations import matrix_to_rot6d
    from nbf.fit import FitConfig, Fitter
    from nbf.fit import priors as P

    bm = load_template()
    nbv = NeuralBodyVolume.from_body_model(bm, num_kernels=200)
    g = torch.Generator().manual_seed(2)
    bank = F.normalize(torch.randn(200, nbv.num_orientations, 8, generator=g), dim=-1)
    bg = F.normalize(torch.randn(8, generator=g), dim=0)
    go = axis_angle_to_matrix(torch.tensor([[math.pi, 0.0, 0.0]]))
    start = axis_angle_to_matrix(0.3 * torch.randn(1, 23, 3, generator=g))
    moved = axis_angle_to_matrix(0.3 * torch.randn(1, 23, 3, generator=g))
    tr = torch.tensor([[0.0, 0.2, 5.0]])
    K = torch.tensor([[100.0, 100.0, 19.5, 19.5]])
    obs = F.normalize(torch.randn(1, 40, 40, 8, generator=g), dim=-1)
    with torch.no_grad():
        z0 = nbv(global_orient=go, body_pose=start, transl=tr).limb_directions[..., 2]
        d = nbv(global_orient=go, body_pose=moved, transl=tr).limb_directions
    expected = ((d[..., 2] - z0) ** 2).sum(-1)  # the limbs' depth change, by hand
    assert torch.allclose(P.limb_depth_prior(d, z0), expected)
    assert expected > 0.05
    args = (matrix_to_rot6d(go), matrix_to_rot6d(moved), tr, torch.zeros(1, 10), obs,
            torch.zeros(1, 40, 40), K)
    anchor = (matrix_to_rot6d(go), matrix_to_rot6d(start), z0)
    # the fixed anchor (a random bank sees depth: the bank-keyed one would drop it)
    cfg = lambda w: FitConfig(depth_anchor_weight=w, bank_depth=False)  # noqa: E731
    losses = [Fitter(nbv, bank, bg, cfg(w)).objective(*args, anchor=anchor)[0]
              for w in (0.0, 0.5)]
    # the same likelihood and priors in both: only the anchor term differs (float32 sums)
    assert torch.allclose(losses[1] - losses[0], 0.5 * expected, atol=1e-5)


def _bank_with_row_cosine(N, O, D, c, g):
    """[N, O, D] unit rows whose pairwise cosine within a kernel is exactly c (c in [0, 1]):
    √c · u + √(1 − c) · e_o with u, e_0 … e_{O−1} orthonormal per kernel (a QR)."""
    q = torch.linalg.qr(torch.randn(N, D, O + 1, generator=g, dtype=torch.float64))[0]
    u, e = q[..., :1].transpose(1, 2), q[..., 1:].transpose(1, 2)  # N x 1 x D, N x O x D
    return (math.sqrt(c) * u + math.sqrt(1.0 - c) * e).float()


def test_bank_depth_blindness_is_the_rows_mean_cosine_over_the_blind_similarity():
    from nbf.fit import bank_depth_blindness

    g = torch.Generator().manual_seed(4)
    for c, blind, expected in ((1.0, 0.8, 1.0), (0.0, 0.8, 0.0), (0.4, 0.8, 0.5),
                               (0.9, 0.8, 1.0), (0.6, 1.0, 0.6)):
        bank = _bank_with_row_cosine(50, 4, 8, c, g)
        # float32 rows: cosines exact to about 1e-7
        assert bank_depth_blindness(bank, blind) == pytest.approx(expected, abs=1e-6), c
    e = torch.eye(8)
    anti = torch.stack([e[0], -e[0], e[1], -e[1]])[None]  # mean cosine −1/3: clamped to 0
    assert bank_depth_blindness(anti, 0.8) == 0.0


def test_a_bank_of_identical_rows_keeps_the_anchor_and_orthogonal_rows_drop_it():
    """The bank-keyed anchor and lr (FitConfig.bank_depth): rows that are one feature give the
    fixed settings' fit bit for bit; orthogonal rows give the fit without the anchor at
    ``seeing_lr``, bit for bit."""
    import dataclasses

    from nbf.fit import FitConfig, Fitter, Stage

    bm = load_template()
    nbv = NeuralBodyVolume.from_body_model(bm, num_kernels=200)
    g = torch.Generator().manual_seed(5)
    O = nbv.num_orientations
    one = F.normalize(torch.randn(200, 1, 8, generator=g), dim=-1).expand(200, O, 8).contiguous()
    orth = _bank_with_row_cosine(200, O, 8, 0.0, g)
    bg = F.normalize(torch.randn(8, generator=g), dim=0)
    go = axis_angle_to_matrix(torch.tensor([[math.pi, 0.0, 0.0]]))
    bp = axis_angle_to_matrix(0.3 * torch.randn(1, 23, 3, generator=g))
    tr = torch.tensor([[0.0, 0.2, 5.0]])
    K = torch.tensor([[100.0, 100.0, 19.5, 19.5]])
    feats = F.normalize(torch.randn(1, 8, 40, 40, generator=g), dim=1)
    base = FitConfig(stages=(Stage(3, ("global_orient", "body_pose")),), flip_check=False,
                     cuda_graph=False, lr=0.01, seeing_lr=0.03, depth_anchor_weight=0.5)

    def fit(bank, **kw):
        f = Fitter(nbv, bank, bg, dataclasses.replace(base, **kw))
        return f, f.fit(feats, K, go, bp, transl=tr)

    f, r = fit(one)
    assert (f.depth_anchor_weight, f.lr) == (0.5, 0.01)
    _, ref = fit(one, bank_depth=False)
    assert torch.equal(r.body_pose, ref.body_pose) and torch.equal(r.loss, ref.loss)
    f, r = fit(orth)
    assert (f.depth_anchor_weight, f.lr) == (0.0, 0.03)
    _, ref = fit(orth, bank_depth=False, depth_anchor_weight=0.0, lr=0.03)
    assert torch.equal(r.body_pose, ref.body_pose) and torch.equal(r.loss, ref.loss)
    _, fixed = fit(orth, bank_depth=False)  # and the keyed settings do change this fit
    assert not torch.allclose(r.body_pose, fixed.body_pose)
