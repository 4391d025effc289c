"""nbf.fit with oracle features: the observed map is the feature bank rendered at a known pose
(normalised per pixel) plus noise, background pixels the background feature plus noise.

Sizes: a 200-kernel NBV, 40 x 40 feature maps, D = 16, B = 2, the release's 120 steps.
"""

import dataclasses
import math
import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from nbf.body import load_template
from nbf.body.rotations import axis_angle_to_matrix, matrix_to_rot6d, rot6d_to_matrix
from nbf.camera import flip_180
from nbf.fit import RELEASE_FIT, TRANSL_STAGES, FitConfig, Fitter, Stage, load_gmm_prior
from nbf.fit import priors as P
from nbf.fit.likelihood import _NORM_EPS, ROBUST_TEMPERATURE, scores_to_loss
from nbf.nbv import NeuralBodyVolume, OrientationConfig

S, D, B = 40, 16, 2
NOISE = 0.3  # per-pixel noise norm before renormalising (cosine to the clean feature ≈ 0.96)
PERTURB_DEG = 20.0
PERTURBED_JOINTS = (0, 1, 3, 4, 15, 16, 17, 18)  # hips, knees, shoulders, elbows (body_pose)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scene():
    bm = load_template()
    # the paper's bins: their smooth vMF weights are what this rendered oracle (soft weights,
    # random bank) rewards; with the depth bins (the default) the 20° start below ends at
    # 0.32-0.37 of its joint error on sample 0 over three bank seeds (paper: 0.13-0.18), and
    # the flip check's choice on sample 1 is a coin toss (init and flip 2e-4 apart)
    nbv = NeuralBodyVolume.from_body_model(bm, num_kernels=200,
                                           orientation=OrientationConfig(scheme="paper"))
    g = torch.Generator().manual_seed(1)
    bank = F.normalize(torch.randn(nbv.num_kernels, nbv.num_orientations, D, generator=g), dim=-1)
    bg = F.normalize(torch.randn(D, generator=g), dim=0)
    K = torch.tensor([[100.0, 100.0, 19.5, 19.5]]).repeat(B, 1)
    go = axis_angle_to_matrix(torch.tensor([[math.pi, 0.0, 0.0]])).repeat(B, 1, 1)  # facing us
    bp = torch.zeros(B, 23, 3)
    bp[:, 15, 2], bp[:, 16, 2] = -1.0, 1.0  # arms lowered
    bp[:, 17, 1], bp[:, 18, 1] = -0.5, 0.5  # elbows bent
    bp[1, 0, 0], bp[1, 3, 0] = -0.4, 0.6  # sample 1: left thigh lifted, knee bent
    tr = torch.tensor([[0.0, 0.2, 5.5]]).repeat(B, 1)
    return dict(bm=bm, nbv=nbv, bank=bank, bg=bg, K=K, go=go, bp=axis_angle_to_matrix(bp),
                bp_aa=bp, tr=tr, g=g)


def observe(sc, go, bp, tr):
    """Oracle feature map [B, D, S, S], the true soft silhouette [B, S, S] and joints."""
    nbv, bank = sc["nbv"], sc["bank"]
    with torch.no_grad():
        out = nbv(global_orient=go, body_pose=bp, transl=tr)
        feats = torch.einsum("bno,nod->bnd", out.orientation_weights, bank)
        r = nbv.render(out, feats, sc["K"], (S, S))
        m = r.weights.sum(-1, keepdim=True).clamp(0, 1)
        f = m * F.normalize(r.features, dim=-1, eps=1e-6) + (1 - m) * sc["bg"]
        noise = torch.randn(f.shape, generator=sc["g"]) * (NOISE / math.sqrt(D))
        f = F.normalize(f + noise, dim=-1)
    return f.permute(0, 3, 1, 2).contiguous(), m[..., 0], out.joints


def perturbed_init(sc):
    g = torch.Generator().manual_seed(2)
    aa = sc["bp_aa"].clone()
    for j in PERTURBED_JOINTS:
        axis = F.normalize(torch.randn(B, 3, generator=g), dim=-1)
        aa[:, j] = aa[:, j] + axis * math.radians(PERTURB_DEG)
    tr = sc["tr"] + torch.tensor([0.08, -0.06, 0.3])
    return axis_angle_to_matrix(aa), tr


def joint_error(joints, truth):
    return (joints - truth).norm(dim=-1).mean(-1)  # B, metres


def test_fit_from_a_perturbed_pose_cuts_the_joint_error(scene):
    feats, _, truth = observe(scene, scene["go"], scene["bp"], scene["tr"])
    bp0, tr0 = perturbed_init(scene)
    # the release schedule freezes the translation after stage 1 (see TRANSL_STAGES). The
    # release's lr and no depth anchor: the defaults' anchor holds the start's limb depth, which
    # here is 20° off, and their lr is a tenth (they end at 0.25 and 0.43 of the start's error)
    cfg = dataclasses.replace(RELEASE_FIT, stages=TRANSL_STAGES)
    fitter = Fitter(scene["nbv"], scene["bank"], scene["bg"], cfg, body_model=scene["bm"])
    with torch.no_grad():
        before = joint_error(scene["nbv"](global_orient=scene["go"], body_pose=bp0,
                                          transl=tr0).joints, truth)
    res = fitter.fit(feats, scene["K"], scene["go"], bp0, None, tr0)
    after = joint_error(res.joints, truth)
    assert (after <= 0.3 * before).all(), (before, after)
    assert res.loss_trace.shape == (120, B) and res.occlusion.shape == (B, S, S)
    assert res.joints_lsp.shape == (B, 14, 3) and res.kernel_means.shape == (B, 200, 3)
    assert (res.loss <= res.loss_trace.min(0).values + 1e-6).all()  # the best iterate is kept
    assert (res.hypothesis == 0).all()


def test_robust_likelihood_beats_plain_under_clutter_and_maps_it(scene):
    feats, m_true, truth = observe(scene, scene["go"], scene["bp"], scene["tr"])
    # 40 % of the map: a full-width band over hips and legs. Clutter features are random unit
    # vectors pulled to the background side (normalize(u + b)): contrastive training pushes
    # non-body features away from the kernels and towards the background model, which is what
    # the outlier process relies on (a purely random feature is evidence for neither model).
    rows = slice(20, 36)
    g = torch.Generator().manual_seed(3)
    u = F.normalize(torch.randn(B, D, rows.stop - rows.start, S, generator=g), dim=1)
    feats = feats.clone()
    feats[:, :, rows] = F.normalize(u + scene["bg"][None, :, None, None], dim=1)
    clutter = torch.zeros(B, S, S, dtype=torch.bool)
    clutter[:, rows] = True
    bp0, tr0 = perturbed_init(scene)
    errs, occ = {}, None
    for robust in (False, True):
        # the release's temperature: the outlier process explains the band away only where the
        # temperature is small against the gap between the body's and the background's scores,
        # which this random bank keeps small (at the default 0.2, tuned on the trained network's
        # features, a sample of this scene goes astray on each of 8 clutter draws; docs/fit.md)
        cfg = FitConfig(robust=robust, stages=TRANSL_STAGES, temperature=ROBUST_TEMPERATURE)
        fitter = Fitter(scene["nbv"], scene["bank"], scene["bg"], cfg)
        res = fitter.fit(feats, scene["K"], scene["go"], bp0, None, tr0)
        errs[robust] = joint_error(res.joints, truth)
        occ = res.occlusion
    assert errs[True].mean() < errs[False].mean(), errs
    hidden = clutter & (m_true > 0.5)  # body pixels under the clutter
    marked = occ > 0.5
    iou = (hidden & marked).sum((1, 2)).float() / (hidden | marked).sum((1, 2)).float()
    assert (iou >= 0.5).all(), iou


def test_flip_check_chooses_the_unflipped_body(scene):
    feats, _, truth = observe(scene, scene["go"], scene["bp"], scene["tr"])
    nbv = scene["nbv"]
    root = nbv(global_orient=scene["go"], body_pose=scene["bp"], transl=scene["tr"]).joints[:, 0]
    go_f, bp_f, tr_f = flip_180(scene["go"], scene["bp"], scene["tr"], root)
    cfg = FitConfig(stages=(Stage(0, ("global_orient",)),), flip_check=True)  # no steps
    fitter = Fitter(nbv, scene["bank"], scene["bg"], cfg)
    res = fitter.fit(feats, scene["K"], go_f, bp_f, None, tr_f)
    assert (res.hypothesis == 1).all()
    # float32 rotations composed twice: ~1e-6 m on joints a few metres away
    assert joint_error(res.joints, truth).max() < 1e-4
    res2 = Fitter(nbv, scene["bank"], scene["bg"], cfg).fit(
        feats, scene["K"], scene["go"], scene["bp"], None, scene["tr"])
    assert (res2.hypothesis == 0).all()


def test_two_hypotheses_keep_the_better_one(scene):
    feats, _, truth = observe(scene, scene["go"], scene["bp"], scene["tr"])
    nbv = scene["nbv"]
    root = nbv(global_orient=scene["go"], body_pose=scene["bp"], transl=scene["tr"]).joints[:, 0]
    go_f, bp_f, tr_f = flip_180(scene["go"], scene["bp"], scene["tr"], root)
    cfg = FitConfig(two_hypotheses=True, stages=(Stage(3, ("global_orient", "transl")),))
    fitter = Fitter(nbv, scene["bank"], scene["bg"], cfg)
    res = fitter.fit(feats, scene["K"], go_f, bp_f, None, tr_f)
    assert (res.hypothesis == 1).all() and res.loss_trace.shape == (3, B)
    assert joint_error(res.joints, truth).max() < 0.05


def test_second_start_wins_where_the_init_is_wrong(scene):
    feats, _, truth = observe(scene, scene["go"], scene["bp"], scene["tr"])
    nbv = scene["nbv"]
    # a wrong start: turned 90° about the vertical, the thighs lifted
    turn = axis_angle_to_matrix(torch.tensor([[0.0, math.pi / 2, 0.0]]))
    aa = scene["bp_aa"].clone()
    aa[:, 0, 0] = aa[:, 1, 0] = -1.0
    wrong = (scene["go"] @ turn, axis_angle_to_matrix(aa), scene["tr"] + 0.05)
    right = (scene["go"], scene["bp"], scene["tr"])
    # sample 0 starts wrong with the right second start, sample 1 the other way round
    first = [torch.cat([w[:1], r[1:]]) for w, r in zip(wrong, right)]
    second = [torch.cat([r[:1], w[1:]]) for w, r in zip(wrong, right)]
    cfg = FitConfig(stages=(Stage(3, ("global_orient", "transl")),))
    fitter = Fitter(nbv, scene["bank"], scene["bg"], cfg)
    res = fitter.fit(feats, scene["K"], first[0], first[1], None, first[2],
                     second=(second[0], second[1], None, second[2]))
    assert res.hypothesis[0] >= 2 and res.hypothesis[1] <= 1, res.hypothesis
    assert joint_error(res.joints, truth).max() < 0.05
    # the kept loss is the lower of the two starts' fits run apart (float32: the batched
    # and the separate fits run the same per-row operations; 1e-5 of a loss of order 0.1)
    apart = [fitter.fit(feats, scene["K"], x[0], x[1], None, x[2]).loss for x in (first, second)]
    assert torch.allclose(res.loss, torch.minimum(*apart), atol=1e-5), (res.loss, apart)
    assert (apart[0][:1] > apart[1][:1]).all() and (apart[0][1:] < apart[1][1:]).all()
    with pytest.raises(ValueError, match="two_hypotheses"):
        Fitter(nbv, scene["bank"], scene["bg"], dataclasses.replace(cfg, two_hypotheses=True)
               ).fit(feats, scene["K"], *first[:2], None, first[2],
                     second=(second[0], second[1], None, second[2]))


def test_second_start_option_is_checked():
    with pytest.raises(ValueError, match="second_start"):
        FitConfig(second_start="mean")


def test_likelihood_scores_and_occlusion_posterior():
    s_obj = torch.tensor([[[1.0, -0.5, 0.2]]])
    s_bg = torch.tensor([[[0.0, 0.8, 0.9]]])
    mask = torch.tensor([[[1.0, 1.0, 0.0]]])
    plain, _ = scores_to_loss(s_obj, s_bg, mask, robust=False)
    assert torch.allclose(plain, torch.tensor([1 - (1.0 + -0.5 + 0.9) / 3]))
    robust, occ = scores_to_loss(s_obj, s_bg, mask, robust=True, temperature=0.1)
    a = torch.tensor([1.0, 0.25, 0.95])
    c = torch.tensor([0.5, 0.9, 0.95])
    ref = 0.1 * torch.log(0.5 * torch.exp(a / 0.1) + 0.5 * torch.exp(c / 0.1))
    assert torch.allclose(robust, 1 - ref.mean()[None], atol=1e-6)
    assert occ[0, 0, 0] < 0.01 and occ[0, 0, 1] > 0.99 and occ[0, 0, 2] == 0


def test_euler_and_angle_limit_prior():
    g = torch.Generator().manual_seed(4)
    ang = (torch.rand(50, 3, generator=g) - 0.5) * torch.tensor([6.0, 3.0, 6.0])
    rx, ry, rz = (axis_angle_to_matrix(torch.eye(3)[i] * ang[:, i:i + 1]) for i in range(3))
    assert torch.allclose(P.matrix_to_euler_xyz(rx @ ry @ rz), ang, atol=1e-4)
    lim = P.angle_limits_radians()
    inside = torch.eye(3).expand(1, 23, 3, 3).clone()
    inside[0, 3] = axis_angle_to_matrix(torch.tensor([0.5, 0.0, 0.0]))  # left knee bent 29°
    assert P.angle_limit_prior(inside, lim).item() == 0.0
    bad = inside.clone()
    bad[0, 3] = axis_angle_to_matrix(torch.tensor([-0.3, 0.0, 0.0]))  # knee bent forwards
    assert abs(P.angle_limit_prior(bad, lim).item() - 0.09) < 1e-4


def test_angle_limit_prior_allows_an_elbow_bent_past_90_degrees():
    # the table allows the left elbow y in [-150°, 0]: bent 110° is legal, 160° is 10° over.
    # Built from the table's own Euler convention, R = Rx(x) Ry(y) Rz(z).
    lim = P.angle_limits_radians()
    left_elbow = 17  # body_pose index of SMPL joint 18

    def pose(x_deg, y_deg, z_deg):
        ang = torch.deg2rad(torch.tensor([x_deg, y_deg, z_deg]))
        r = [axis_angle_to_matrix(torch.eye(3)[i] * ang[i]) for i in range(3)]
        p = torch.eye(3).expand(1, 23, 3, 3).clone()
        p[0, left_elbow] = r[0] @ r[1] @ r[2]
        return p

    assert P.angle_limit_prior(pose(-5.0, -110.0, 2.0), lim).item() < 1e-8
    over = P.angle_limit_prior(pose(-5.0, -160.0, 2.0), lim).item()
    # float32 Euler angles recovered through asin / atan2: ~1e-5 rad, 1e-3 of 0.0305 rad²
    assert abs(over - math.radians(10.0) ** 2) < 1e-4, over
    # the other branch's triple is the same rotation (the identity the prior relies on)
    e = P.matrix_to_euler_xyz(pose(-5.0, -110.0, 2.0))[0, left_elbow]
    alt = torch.stack([e[0] + math.pi, math.pi - e[1], e[2] + math.pi])
    r = [axis_angle_to_matrix(torch.eye(3)[i] * alt[i]) for i in range(3)]
    torch.testing.assert_close(r[0] @ r[1] @ r[2], pose(-5.0, -110.0, 2.0)[0, left_elbow],
                               atol=1e-5, rtol=0)


def test_angle_limit_excess_reads_the_branch_the_prior_charges():
    # the gallery's check: a legal 110° elbow bend has no excess (the principal triple alone
    # reads it as x 155°, z 179°: far past the elbow's x and z limits); 160° is 10° over
    lim = P.angle_limits_radians()
    left_elbow = 17

    def pose(y_deg):
        ang = torch.deg2rad(torch.tensor([-5.0, y_deg, 2.0]))
        r = [axis_angle_to_matrix(torch.eye(3)[i] * ang[i]) for i in range(3)]
        p = torch.eye(3).expand(1, 23, 3, 3).clone()
        p[0, left_elbow] = r[0] @ r[1] @ r[2]
        p[0, 3] = axis_angle_to_matrix(torch.tensor([-0.3, 0.0, 0.0]))  # knee 0.3 rad forwards
        return p

    legal, over = P.angle_limit_excess(pose(-110.0), lim), P.angle_limit_excess(pose(-160.0), lim)
    e = P.matrix_to_euler_xyz(pose(-110.0))[0, left_elbow]
    assert torch.rad2deg(e[0]).abs() > 150  # the principal triple is far outside the box
    # float32 asin / atan2: ~1e-5 rad
    assert legal[0, left_elbow].item() < 1e-5
    assert abs(over[0, left_elbow].item() - math.radians(10.0)) < 1e-4
    assert abs(legal[0, 3].item() - 0.3) < 1e-5  # the knee's excess is read on either call
    assert (legal[0, [i for i in range(23) if i not in (3, left_elbow)]] == 0).all()


def test_bend_prior_penalises_the_wrong_direction():
    aa = torch.zeros(2, 23, 3)
    aa[0, 3, 0] = 1.0  # left knee bent the natural way (+x)
    aa[1, 3, 0] = -1.0  # hyper-extended
    v = P.bend_prior(aa)
    assert torch.allclose(v, torch.tensor([3 + math.exp(-2), 3 + math.exp(2)]))


def test_gmm_prior_loader(tmp_path):
    rng = np.random.default_rng(0)
    means = rng.normal(size=(2, 69))
    covars = np.stack([np.eye(69) * 0.5, np.eye(69) * 2.0])
    weights = np.array([0.3, 0.7])
    path = tmp_path / "gmm_02.pkl"
    with open(path, "wb") as fh:
        pickle.dump({"means": means, "covars": covars, "weights": weights}, fh, protocol=2)
    gmm = load_gmm_prior(path)
    x = torch.as_tensor(rng.normal(size=(3, 69)), dtype=torch.float32)
    ref = []
    for k in range(2):
        d = x.double().numpy() - means[k]
        _, logdet = np.linalg.slogdet(covars[k])
        q = np.einsum("bi,ij,bj->b", d, np.linalg.inv(covars[k]), d)
        ref.append(0.5 * q - (np.log(weights[k]) - 34.5 * np.log(2 * np.pi) - 0.5 * logdet))
    assert np.allclose(gmm(x).numpy(), np.min(ref, axis=0), rtol=1e-5)
    with pytest.raises(ValueError, match="means"):
        bad = tmp_path / "bad.pkl"
        bad.write_bytes(pickle.dumps({"covars": covars}))
        load_gmm_prior(bad)


def test_keypoint_prior_is_zero_at_the_projection_and_saturates():
    joints = torch.tensor([[[0.1, -0.2, 4.0], [0.0, 0.3, 5.0]]])
    K = torch.tensor([[100.0, 100.0, 20.0, 20.0]])
    uv = P.project(joints, K)
    kp = torch.cat([uv, torch.ones(1, 2, 1)], -1)
    assert P.keypoint_prior(joints, kp, K, 5.0).item() < 1e-10
    far = kp.clone()
    far[..., :2] += 1e4
    assert abs(P.keypoint_prior(joints, far, K, 5.0).item() - 1.0) < 1e-3


def test_rotation_anchor_prior_is_the_chordal_distance():
    # ‖R − R₀‖²_F = 4 (1 − cos θ) for two rotations θ apart, whatever the axis
    g = torch.Generator().manual_seed(4)
    R0 = axis_angle_to_matrix(torch.randn(6, 3, generator=g))
    axis = F.normalize(torch.randn(6, 3, generator=g), dim=-1)
    theta = torch.linspace(0.0, math.pi, 6)
    R = R0 @ axis_angle_to_matrix(axis * theta[:, None])
    got = P.rotation_anchor_prior(R[:, None], R0[:, None])  # [B, 1, 3, 3]: one rotation each
    assert torch.allclose(got, 4 * (1 - torch.cos(theta)), atol=1e-5)  # float32 round-off


def test_anchor_holds_the_orientation_where_the_likelihood_pulls(scene):
    """The init turned 25° about the vertical axis: the plain fit turns it back towards the
    truth; with a heavy orientation anchor it stays near where it started."""
    feats, _, _ = observe(scene, scene["go"], scene["bp"], scene["tr"])
    turn = axis_angle_to_matrix(torch.tensor([[0.0, math.radians(25.0), 0.0]]))
    go0 = turn @ scene["go"]
    stages = (Stage(30, ("global_orient", "transl")),)

    def moved_deg(w):
        # the release's lr (0.02: the turn needs room) and no depth anchor
        cfg = dataclasses.replace(RELEASE_FIT, stages=stages, flip_check=False,
                                  anchor_orient_weight=w)
        res = Fitter(scene["nbv"], scene["bank"], scene["bg"], cfg).fit(
            feats, scene["K"], go0, scene["bp"], None, scene["tr"])
        rel = res.global_orient @ go0.transpose(1, 2)
        return torch.rad2deg(torch.acos(((rel.diagonal(0, 1, 2).sum(-1) - 1) / 2).clamp(-1, 1)))

    free, held = moved_deg(0.0), moved_deg(100.0)
    assert (free > 10.0).all(), free
    # the anchor's pull grows with the distance while the likelihood's stays bounded, so a
    # heavy one stops the turn near the start; Adam's step (~lr = 0.02 in 6D, about 1°) bounds
    # how far it can overshoot
    assert (held < 4.0).all(), held


def test_anchor_is_the_chosen_hypothesis_start(scene):
    """Zero steps: the anchor adds nothing at the start, also when the flip check took the
    flip (an anchor at the unflipped init would add 8 · weight there)."""
    nbv = scene["nbv"]
    feats, _, _ = observe(scene, scene["go"], scene["bp"], scene["tr"])
    root = nbv(global_orient=scene["go"], body_pose=scene["bp"], transl=scene["tr"]).joints[:, 0]
    go_f, bp_f, tr_f = flip_180(scene["go"], scene["bp"], scene["tr"], root)
    loss = {}
    for w in (0.0, 1.0):
        cfg = FitConfig(stages=(Stage(0, ("global_orient",)),), anchor_orient_weight=w,
                        anchor_pose_weight=w, flip_check=True)
        res = Fitter(nbv, scene["bank"], scene["bg"], cfg).fit(feats, scene["K"], go_f, bp_f,
                                                               None, tr_f)
        assert (res.hypothesis == 1).all()
        loss[w] = res.loss
    # 6D → matrix → 6D round trip of the start: ~1e-7 per entry
    assert torch.allclose(loss[0.0], loss[1.0], atol=1e-5)


def test_fit_options_parse_to_config_fields():
    from nbf.fit import parse_fit_option

    assert parse_fit_option("anchor_orient_weight=0.5") == ("anchor_orient_weight", 0.5)
    assert parse_fit_option("flip_check=false") == ("flip_check", False)
    assert parse_fit_option("two_hypotheses=1") == ("two_hypotheses", True)
    assert parse_fit_option("max_kernels_per_pixel=8") == ("max_kernels_per_pixel", 8)
    assert parse_fit_option(" lr = 0.01 ") == ("lr", 0.01)
    for bad, match in (("stages=3", "one of"), ("lr", "KEY=VALUE"), ("nope=1", "one of"),
                       ("flip_check=maybe", "bool"), ("lr=fast", "float")):
        with pytest.raises(ValueError, match=match):
            parse_fit_option(bad)


def test_bad_inputs_name_the_argument(scene):
    fitter = Fitter(scene["nbv"], scene["bank"], scene["bg"])
    feats = torch.zeros(B, D, S, S)
    with pytest.raises(ValueError, match="features"):
        fitter.fit(torch.zeros(B, D + 1, S, S), scene["K"], scene["go"], scene["bp"], None,
                   scene["tr"])
    with pytest.raises(ValueError, match="intrinsics"):
        fitter.fit(feats, scene["K"][:1], scene["go"], scene["bp"], None, scene["tr"])
    with pytest.raises(ValueError, match="transl"):
        fitter.fit(feats, scene["K"], scene["go"], scene["bp"], None, None)
    with pytest.raises(ValueError, match="bank"):
        Fitter(scene["nbv"], scene["bank"][:, :2], scene["bg"])
    with pytest.raises(ValueError, match="lr"):
        FitConfig(lr=0.0)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_graph_captured_steps_equal_eager_steps(scene):
    dev = torch.device("cuda")
    nbv = NeuralBodyVolume.from_body_model(load_template(), num_kernels=200).to(dev)
    feats, _, _ = observe(scene, scene["go"], scene["bp"], scene["tr"])
    bp0, tr0 = perturbed_init(scene)
    args = [t.to(dev) for t in (feats, scene["K"], scene["go"], bp0)]
    stages = (Stage(4, ("global_orient", "transl")), Stage(6, ("global_orient", "body_pose")))
    out = {}
    for graph in (False, True):
        cfg = FitConfig(stages=stages, cuda_graph=graph)
        fitter = Fitter(nbv, scene["bank"].to(dev), scene["bg"].to(dev), cfg)
        out[graph] = fitter.fit(*args, None, tr0.to(dev))
        again = fitter.fit(*args, None, tr0.to(dev))  # a replayed graph starts from a clean state
        assert torch.allclose(again.loss_trace, out[graph].loss_trace, atol=1e-5)
    # the renderer's backward sums with atomics: the two runs may differ in float rounding
    # only, ~1e-6 relative per step, compounded over 10 Adam steps
    assert torch.allclose(out[True].loss_trace, out[False].loss_trace, atol=1e-4)
    assert torch.allclose(matrix_to_rot6d(out[True].body_pose),
                          matrix_to_rot6d(out[False].body_pose), atol=1e-4)
    assert torch.allclose(out[True].transl, out[False].transl, atol=1e-4)


# ---------------------------------------------------------------- the object score's references
# The fitter scores the orientation blocks from the render's slots. The two other forms of the
# same computation live here, as references: the blocks rendered densely and scored term by
# term, and the blocks and weights rendered in one call, with or without the weights' pose
# gradient.

def blocks_score(R, pi, f, O):
    """s_obj [B, h, w] by the formula of nbf.fit.likelihood's module doc from dense blocks
    R [B, h, w, O·D], weights pi [B, h, w, O] and unit features f [B, h, w, D]."""
    phi = R.reshape(*R.shape[:-1], O, -1)
    u = (phi * f[..., None, :]).sum(-1) / phi.norm(dim=-1).clamp_min(_NORM_EPS)
    return (pi * u).sum(-1) / (pi.sum(-1) + _NORM_EPS)


def one_call_loss(nbv, out, bank, obs, s_bg, K, detach=False):
    """The robust loss [B] with blocks and weights rendered in one call, [B, N, O·D + O]
    (``detach``: the weights without their pose gradient), under the soft mask."""
    N, O, Dd = bank.shape
    w = out.orientation_weights.detach() if detach else out.orientation_weights
    channels = torch.cat([bank.reshape(1, N, O * Dd).expand(w.shape[0], N, O * Dd), w], dim=-1)
    r = nbv.render(out, channels, K, tuple(obs.shape[1:3]))
    s_obj = blocks_score(r.features[..., :O * Dd], r.features[..., O * Dd:], obs, O)
    return scores_to_loss(s_obj, s_bg, r.weights.sum(-1).clamp(0.0, 1.0), robust=True)[0]


@pytest.mark.parametrize("seed,k", [(8, 5), (5, 1), (6, 3)])
def test_slot_object_score_equals_the_rendered_blocks_score(seed, k):
    from nbf.fit.likelihood import slot_object_score

    g = torch.Generator().manual_seed(seed)
    b, h, w, n, o, d = 2, 3, 4, 7, 3, 6
    bank = F.normalize(torch.randn(n, o, d, generator=g, dtype=torch.double), dim=-1)
    f = F.normalize(torch.randn(b, h, w, d, generator=g, dtype=torch.double), dim=-1)
    idx = torch.randint(-1, n, (b, h, w, k), generator=g, dtype=torch.int32)
    idx[0, 0, 0] = -1  # a pixel no kernel reaches
    valid = (idx >= 0).double()
    wts = (torch.rand(b, h, w, k, generator=g, dtype=torch.double) * valid).requires_grad_()
    pi = torch.rand(b, h, w, o, generator=g, dtype=torch.double).requires_grad_()
    # the blocks as the renderer forms them: Φ_o = Σ_s w_s φ_{k_s o}, built slot by slot
    phi = torch.zeros(b, h, w, o, d, dtype=torch.double)
    for s in range(k):
        rows = bank[idx[..., s].long().clamp_min(0)]  # B x h x w x O x D
        phi = phi + (wts[..., s] * valid[..., s])[..., None, None] * rows
    ref = blocks_score(phi.reshape(b, h, w, o * d), pi, f, o)
    got = slot_object_score(idx, wts, pi, f, bank)
    assert torch.allclose(got, ref, atol=1e-12) and got[0, 0, 0] == 0
    # the slots' analytic backward against autograd through the dense blocks, one cotangent
    cot = torch.randn(b, h, w, generator=g, dtype=torch.double)
    g_got = torch.autograd.grad((got * cot).sum(), (wts, pi))
    g_ref = torch.autograd.grad((ref * cot).sum(), (wts, pi))
    assert torch.allclose(g_got[0], g_ref[0], atol=1e-10)
    assert torch.allclose(g_got[1], g_ref[1], atol=1e-10)
    assert torch.autograd.gradcheck(
        lambda w_, p_: slot_object_score(idx, w_, p_, f, bank),
        (wts.detach().requires_grad_(), pi.detach().requires_grad_()))


def test_the_slot_render_equals_the_one_call_references(scene):
    from nbf.fit.likelihood import background_score, likelihood

    feats, _, _ = observe(scene, scene["go"], scene["bp"], scene["tr"])
    obs = feats.permute(0, 2, 3, 1).contiguous()
    s_bg = background_score(scene["bg"], obs)
    bp0, tr0 = perturbed_init(scene)
    losses, grads = {}, {}
    for form in ("one_call", "detached", "slots"):
        bp6 = matrix_to_rot6d(bp0).requires_grad_(True)
        out = scene["nbv"](global_orient=scene["go"], body_pose=rot6d_to_matrix(bp6), transl=tr0)
        if form == "slots":
            loss = likelihood(scene["nbv"], out, scene["bank"], obs, s_bg, scene["K"],
                              robust=True).loss
        else:
            loss = one_call_loss(scene["nbv"], out, scene["bank"], obs, s_bg, scene["K"],
                                 detach=form == "detached")
        losses[form] = loss.detach()
        grads[form] = torch.autograd.grad(loss.sum(), bp6)[0]
    assert torch.allclose(losses["one_call"], losses["detached"], atol=1e-6)
    # the slots' score: the same dot products and norms, summed per pixel in another order
    assert torch.allclose(losses["one_call"], losses["slots"], atol=1e-6)
    assert torch.allclose(grads["one_call"], grads["slots"], atol=1e-5, rtol=1e-4)
    # the orientation weights carry a pose gradient of their own
    assert not torch.allclose(grads["slots"], grads["detached"], atol=1e-5, rtol=1e-4)
