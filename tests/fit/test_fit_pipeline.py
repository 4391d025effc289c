"""The inference pipeline: network → regression init → fitting, on a random small network."""

import math

import pytest
import torch

from nbf.body import load_template
from nbf.camera import crop_intrinsics, translation_to_weak_perspective
from nbf.fit import FitConfig, Stage
from nbf.fit.pipeline import NBFPipeline
from nbf.model import FeatureBank, NBFNet, NetConfig
from nbf.nbv import NeuralBodyVolume

S = 64  # crop side (a multiple of 32): a 16 x 16 feature map


@pytest.fixture(scope="module")
def pipeline():
    torch.manual_seed(0)
    body = load_template()
    nbv = NeuralBodyVolume.from_body_model(body, num_kernels=100)
    net = NBFNet(NetConfig(feature_dim=8, encoder_stages=3, head_hidden=64))
    bank = FeatureBank(100, nbv.num_orientations, 8, queue_size=16)
    # the single-pass regression: the averaged ones have their own tests
    cfg = FitConfig(stages=(Stage(3, ("global_orient", "transl")),
                            Stage(3, ("global_orient", "body_pose"))), cuda_graph=False,
                    flip_regression=False, regression_roll=0.0)
    return NBFPipeline(net, bank, nbv, body, cfg)


def test_regression_translation_inverts_to_the_predicted_camera(pipeline):
    images = torch.randn(2, 3, S, S)
    K = crop_intrinsics(2, focal=5000.0 * S / 320, crop_size=S)
    reg, feats = pipeline.regress(images, K)
    assert feats.shape == (2, 8, S // 4, S // 4)
    cam = pipeline.net(images).cam
    # t_z = 2 f / (S s) with the crop's own focal length: inverting with that f gives back s
    back = translation_to_weak_perspective(reg.transl, focal=float(K[0, 0]), crop_size=S)
    torch.testing.assert_close(back, cam, rtol=1e-5, atol=1e-6)
    assert reg.joints_lsp.shape == (2, 14, 3)
    # the posed body sits at the translation: its mean depth is t_z give or take a body's depth
    assert torch.allclose(reg.joints[:, :, 2].mean(1), reg.transl[:, 2], atol=0.5)


def test_fit_starts_from_the_regression_and_returns_both(pipeline):
    images = torch.randn(2, 3, S, S)
    K = crop_intrinsics(2, focal=5000.0 * S / 320, crop_size=S)
    out = pipeline(images, K)
    assert out.fit is not None and out.fit.joints_lsp.shape == (2, 14, 3)
    assert out.fit.loss_trace.shape[0] == 6
    assert out.fit.occlusion.shape == (2, S // 4, S // 4)
    assert pipeline(images, K, fit=False).fit is None


def test_bad_inputs_are_named(pipeline):
    K = crop_intrinsics(1, crop_size=S)
    with pytest.raises(ValueError, match="square crops"):
        pipeline.regress(torch.zeros(1, 3, S, S + 32), K)
    with pytest.raises(ValueError, match="multiple of 32"):
        pipeline.regress(torch.zeros(1, 3, 40, 40), K)
    with pytest.raises(ValueError, match="crop_intrinsics"):
        pipeline.regress(torch.zeros(1, 3, S, S), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="bank"):
        NBFPipeline(pipeline.net, FeatureBank(50, 4, 8), pipeline.nbv, pipeline.body_model)


def test_mirrored_regression_of_a_symmetric_crop_is_the_mirror_image(pipeline):
    # a crop equal to its own mirror image: the network sees the same input twice, so the
    # mirrored estimate must be the first one reflected in x with left and right swapped
    half = torch.randn(2, 3, S, S // 2)
    images = torch.cat([half, half.flip(-1)], -1)
    K = crop_intrinsics(2, focal=5000.0 * S / 320, crop_size=S)
    reg, _ = pipeline.regress(images, K)
    mir = pipeline.mirrored_regression(images, K)
    reflected = reg.joints * torch.tensor([-1.0, 1.0, 1.0])
    # SMPL's 24 joints, mirror partners swapped (an independent list, not the package's)
    perm = [0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20,
            23, 22]
    # float32 joints about t_z ≈ 10 m away; the template is mirror-symmetric to ~1e-6 m
    torch.testing.assert_close(mir.joints[:, perm], reflected, atol=1e-4, rtol=0)
    assert not torch.allclose(mir.joints, reg.joints, atol=1e-3)  # not the identity


def test_flip_regression_is_mirror_equivariant_and_between_the_two(pipeline):
    flip = _with(pipeline, flip_regression=True)
    images = torch.randn(2, 3, S, S)
    K = crop_intrinsics(2, focal=5000.0 * S / 320, crop_size=S)
    one, _ = pipeline.regress(images, K)
    mir = pipeline.mirrored_regression(images, K)
    avg, feats = flip.regress(images, K)
    torch.testing.assert_close(feats, pipeline.regress(images, K)[1])  # the crop's own
    # the mean of the two: β and translation exactly; each rotation orthonormal, proper, and
    # at the midpoint geodesic angle from both (the projection of (R1 + R2) / 2); float32
    # SVD of matrices of norm ~1: 1e-5
    torch.testing.assert_close(avg.betas, (one.betas + mir.betas) / 2)
    torch.testing.assert_close(avg.transl, (one.transl + mir.transl) / 2)
    R = torch.cat([avg.global_orient[:, None], avg.body_pose], 1)
    eye = torch.eye(3).expand_as(R)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(R), torch.ones(()), atol=1e-5)

    def angle(A, B):
        c = ((A.transpose(-1, -2) @ B).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
        return torch.arccos(c.clamp(-1, 1))

    Ra = torch.cat([one.global_orient[:, None], one.body_pose], 1)
    Rb = torch.cat([mir.global_orient[:, None], mir.body_pose], 1)
    torch.testing.assert_close(angle(R, Ra), angle(R, Rb), atol=1e-3, rtol=0)
    torch.testing.assert_close(angle(R, Ra), angle(Ra, Rb) / 2, atol=1e-3, rtol=0)
    # mirror equivariance: the mirrored crops' averaged estimate is this one reflected in x,
    # left and right swapped (SMPL's partner list, independent of the package's; ~1e-6 m
    # template asymmetry, float32 joints about 10 m away)
    Km = K.clone()
    Km[:, 2] = (S - 1) - K[:, 2]
    back, _ = flip.regress(images.flip(-1), Km)
    perm = [0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20,
            23, 22]
    torch.testing.assert_close(back.joints[:, perm], avg.joints * torch.tensor([-1.0, 1.0, 1.0]),
                               atol=1e-4, rtol=0)
    # and the pipeline starts its fit from it
    out = flip(images, K, fit=False)
    torch.testing.assert_close(out.init.joints, avg.joints)


def _blobs(pix, S, sigma=2.0):
    """[n, 1, S, S] images, each a Gaussian blob of ``sigma`` px at one pixel (x, y)."""
    ys, xs = torch.meshgrid(torch.arange(S, dtype=torch.float64),
                            torch.arange(S, dtype=torch.float64), indexing="ij")
    d2 = (xs - pix[:, None, None, 0]) ** 2 + (ys - pix[:, None, None, 1]) ** 2
    return torch.exp(-d2 / (2 * sigma ** 2))[:, None]


@pytest.mark.parametrize("roll,zoom", [(20.0, 1.0), (-35.0, 1.0), (0.0, 0.8), (15.0, 1.25)])
def test_view_crops_is_the_camera_rolled_and_zoomed(roll, zoom):
    from nbf.fit.pipeline import view_crops

    # points in front of an off-centre camera; each drawn as a blob where it projects
    S = 96
    torch.manual_seed(1)
    X = torch.cat([torch.rand(6, 2, dtype=torch.float64) * 0.6 - 0.3,
                   torch.full((6, 1), 3.0, dtype=torch.float64)], 1)
    K = torch.tensor([[110.0, 110.0, 41.0, 52.0]], dtype=torch.float64).expand(6, 4)

    def project(P, K):
        return P[:, :2] / P[:, 2:] * K[:, :2] + K[:, 2:]

    view, Kv, R = view_crops(_blobs(project(X, K), S), K, roll, zoom)
    # the camera-frame rotation, written out: a roll about the optical axis (z), turning x
    # towards y (clockwise on a y-down screen)
    a = math.radians(roll)
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0],
                       [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(R, Rz)
    want = project(X @ Rz.T, Kv)
    # each blob's centre of mass in the view; bilinear resampling of a 2 px Gaussian (zoom ≥
    # 0.8) moves it by well under 0.05 px, and the blobs lie ≥ 8 px inside the border
    ys, xs = torch.meshgrid(torch.arange(S, dtype=torch.float64),
                            torch.arange(S, dtype=torch.float64), indexing="ij")
    w = view[:, 0]
    got = torch.stack([(w * xs).sum((1, 2)), (w * ys).sum((1, 2))], 1) / w.sum((1, 2))[:, None]
    torch.testing.assert_close(got, want, atol=0.05, rtol=0)
    torch.testing.assert_close(Kv[:, :2], K[:, :2] * zoom)


def test_view_regression_turns_the_views_estimate_back(pipeline):
    from nbf.fit.pipeline import Regression

    # a network stand-in that reports the same body in whatever view it is shown: turned
    # back by the roll, that body must be the original rotated by Rᵀ about the camera centre
    torch.manual_seed(2)
    body = pipeline.body_model
    go = torch.linalg.matrix_exp(torch.randn(1, 3, 3) * 0.3 - (torch.randn(1, 3, 3) * 0.3).mT)
    bp = torch.linalg.matrix_exp(0.2 * (lambda A: A - A.mT)(torch.randn(1, 23, 3, 3)))
    betas, transl = torch.randn(1, 10) * 0.5, torch.tensor([[0.2, -0.1, 6.0]])
    posed = body(betas=betas, global_orient=go[:, None], body_pose=bp, transl=transl)
    fixed = Regression(global_orient=go, body_pose=bp, betas=betas, transl=transl,
                       joints=posed.joints, joints_lsp=posed.joints_lsp)
    stub = _with(pipeline)
    stub._regress = lambda images, K: (fixed, None)
    a = math.radians(25.0)
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0],
                       [0.0, 0, 1]])
    images = torch.randn(1, 3, S, S)
    K = crop_intrinsics(1, focal=5000.0 * S / 320, crop_size=S)
    back = stub.view_regression(images, K, roll=25.0)
    # float32 joints about 6 m away: 1e-5 m
    torch.testing.assert_close(back.joints, fixed.joints @ Rz, atol=1e-5, rtol=0)
    torch.testing.assert_close(back.global_orient, Rz.T @ go, atol=1e-6, rtol=0)
    torch.testing.assert_close(back.body_pose, bp)
    # a zoom alone keeps the camera frame
    assert stub.view_regression(images, K, zoom=0.8).joints.equal(fixed.joints)


def test_roll_and_zoom_views_enter_the_mean(pipeline):
    images = torch.randn(2, 3, S, S)
    K = crop_intrinsics(2, focal=5000.0 * S / 320, crop_size=S)
    multi = _with(pipeline, flip_regression=True, regression_roll=10.0, regression_zoom=0.9)
    reg, feats = multi.regress(images, K)
    views = [pipeline.regress(images, K)[0], pipeline.mirrored_regression(images, K)] + [
        pipeline.view_regression(images, K, r, z, mirror=m)
        for r, z in ((10.0, 1.0), (-10.0, 1.0), (0.0, 0.9)) for m in (False, True)]
    # β and translation the plain mean of the eight views (float32 sums of 8 terms)
    torch.testing.assert_close(reg.betas, sum(v.betas for v in views) / 8)
    torch.testing.assert_close(reg.transl, sum(v.transl for v in views) / 8)
    torch.testing.assert_close(feats, pipeline.regress(images, K)[1])  # the crop's own
    for bad in (dict(regression_roll=-1.0), dict(regression_roll=50.0),
                dict(regression_zoom=0.3)):
        with pytest.raises(ValueError, match="regression_"):
            FitConfig(**bad)
    for t in (0.0, -0.2, float("nan")):  # the robust loss divides by it
        with pytest.raises(ValueError, match="temperature must be > 0"):
            FitConfig(temperature=t)


def test_the_median_of_views_is_the_majoritys_estimate(pipeline):
    # three views that agree and two that do not: the geometric median of each part is the
    # majority's point (three unit pulls outweigh any two), the mean is dragged off it
    images = torch.randn(2, 3, S, S)
    K = crop_intrinsics(2, focal=5000.0 * S / 320, crop_size=S)
    a, _ = pipeline.regress(images, K)
    x, y = pipeline.mirrored_regression(images, K), pipeline.view_regression(images, K, 30.0)
    med = pipeline.average_regressions(a, a, x, a, y, median=True)
    mean = pipeline.average_regressions(a, a, x, a, y)
    # float32 Weiszfeld steps towards a data point: within 1e-4 of it in 20 steps
    for f in ("global_orient", "body_pose", "betas", "transl"):
        torch.testing.assert_close(getattr(med, f), getattr(a, f), atol=1e-4, rtol=0)
    assert (mean.joints - a.joints).norm(dim=-1).max() > 1e-2  # the mean is not it
    with pytest.raises(ValueError, match="regression_average"):
        FitConfig(regression_average="mode")
    # the pipeline passes the choice on: its median of 2 + 4 views differs from the mean's
    views = dict(flip_regression=True, regression_roll=15.0)
    r_mean = _with(pipeline, **views).regress(images, K)[0]
    r_med = _with(pipeline, regression_average="median", **views).regress(images, K)[0]
    assert not torch.allclose(r_med.joints, r_mean.joints, atol=1e-5)


def test_second_start_mirror_is_fitted(pipeline):
    from dataclasses import replace

    from nbf.fit.pipeline import NBFPipeline

    def build(**kw):
        cfg = replace(pipeline.config, **kw)
        return NBFPipeline(pipeline.net, pipeline.bank, pipeline.nbv, pipeline.body_model, cfg)

    one, two = build(second_start="none"), build(second_start="mirror")
    images = torch.randn(2, 3, S, S)
    K = crop_intrinsics(2, focal=5000.0 * S / 320, crop_size=S)
    one_out, two_out = one(images, K), two(images, K)
    one_fit, two_fit = one_out.fit, two_out.fit
    # the output carries the start it was given, for the eval's other fits of the same crops
    assert one_out.second is None and len(two_out.second) == 4
    # each sample keeps the lower of the two starts' losses: never above the single start's
    # (the first start's rows are the single fit's; 1e-5 of a loss of order 1)
    assert (two_fit.loss <= one_fit.loss + 1e-5).all(), (two_fit.loss, one_fit.loss)
    assert two_fit.joints_lsp.shape == (2, 14, 3)


def test_two_hypotheses_replace_the_second_start(pipeline):
    from dataclasses import replace

    # the default second start and two_hypotheses each add a row per sample: with
    # two_hypotheses the pipeline fits the init and its flip, and no mirrored start
    assert pipeline.config.second_start == "mirror"
    cfg = replace(pipeline.config, two_hypotheses=True)
    two = NBFPipeline(pipeline.net, pipeline.bank, pipeline.nbv, pipeline.body_model, cfg)
    images = torch.randn(2, 3, S, S)
    K = crop_intrinsics(2, focal=5000.0 * S / 320, crop_size=S)
    fit = two(images, K).fit
    assert set(fit.hypothesis.tolist()) <= {0, 1}


def _with(pipeline, **kw):
    from dataclasses import replace

    return NBFPipeline(pipeline.net, pipeline.bank, pipeline.nbv, pipeline.body_model,
                       replace(pipeline.config, **kw))


def test_fill_view_takes_the_view_of_largest_margin(pipeline):
    from nbf.camera import feature_map_intrinsics
    from nbf.fit.pipeline import FILL_GRID, FILL_SIDE

    torch.manual_seed(1)
    images = torch.randn(3, 3, S, S)
    K = crop_intrinsics(3, focal=5000.0 * S / 320, crop_size=S)
    Kf = feature_map_intrinsics(K, stride=4)
    reg, _ = pipeline.regress(images, K)
    pose = (reg.global_orient, reg.body_pose, reg.betas, reg.transl)
    # the margins by hand: every square of the grid painted 0 in turn, row-major
    side = round(FILL_SIDE * S)
    margins, views = [], []
    for y in range(FILL_GRID):
        for x in range(FILL_GRID):
            y0, x0 = (round(i * (S - side) / (FILL_GRID - 1)) for i in (y, x))
            im = images.clone()
            im[:, :, y0:y0 + side, x0:x0 + side] = 0
            r, f = pipeline.regress(im, K)
            margins.append(pipeline.fitter.start_loss(f, Kf, *pose) - pipeline.fitter.start_loss(
                f, Kf, r.global_orient, r.body_pose, r.betas, r.transl))
            views.append(im)
    margins = torch.stack(margins)  # 16 x 3
    # a threshold between the samples' largest margins: some samples switch, some do not
    top = margins.max(0).values.sort().values
    threshold = float(top[:2].mean())
    got, view = _with(pipeline, fill_margin=threshold,
                      fill_loss_drop=-math.inf).fill_view(images, K, reg)
    want = torch.where(margins.max(0).values > threshold, margins.argmax(0), -1)
    assert view.tolist() == want.tolist() and (view == -1).any() and (view >= 0).any()
    for b, v in enumerate(view.tolist()):
        torch.testing.assert_close(got[b], images[b] if v < 0 else views[v][b], rtol=0, atol=0)
    # the search keeps each sample's chosen view's regression and features: what a second
    # pass of the network over the chosen crops gives (the crop's own where none is taken).
    # Each sample went through the network in another batch there (rows of other views):
    # float32 rounding of batch-dependent kernels only, far below the features' unit norm
    _, feats = pipeline.regress(images, K)
    out, again, start, kept = _with(pipeline, fill_margin=threshold,
                                    fill_loss_drop=-math.inf)._search_views(images, K, reg, feats)
    assert torch.equal(out, got) and again.tolist() == view.tolist()
    second, second_feats = pipeline.regress(got, K)
    torch.testing.assert_close(kept, second_feats, rtol=0, atol=1e-5)
    for name in ("global_orient", "body_pose", "betas", "transl", "joints", "joints_lsp"):
        torch.testing.assert_close(getattr(start, name), getattr(second, name), rtol=0,
                                   atol=1e-5)
    for b in (view < 0).nonzero().flatten().tolist():  # untaken: the crop's own, exactly
        assert torch.equal(kept[b], feats[b]) and torch.equal(start.transl[b], reg.transl[b])


def test_fill_loss_drop_keeps_views_that_lower_the_crop_regressions_loss(pipeline):
    from nbf.camera import feature_map_intrinsics
    from nbf.fit.pipeline import FILL_GRID, FILL_SIDE

    torch.manual_seed(2)
    images = torch.randn(3, 3, S, S)
    K = crop_intrinsics(3, focal=5000.0 * S / 320, crop_size=S)
    Kf = feature_map_intrinsics(K, stride=4)
    reg, feats = pipeline.regress(images, K)
    pose = (reg.global_orient, reg.body_pose, reg.betas, reg.transl)
    crop_loss = pipeline.fitter.start_loss(feats, Kf, *pose)
    side = round(FILL_SIDE * S)
    margins, gaps = [], []
    for y in range(FILL_GRID):
        for x in range(FILL_GRID):
            y0, x0 = (round(i * (S - side) / (FILL_GRID - 1)) for i in (y, x))
            im = images.clone()
            im[:, :, y0:y0 + side, x0:x0 + side] = 0
            r, f = pipeline.regress(im, K)
            held = pipeline.fitter.start_loss(f, Kf, *pose)
            margins.append(held - pipeline.fitter.start_loss(
                f, Kf, r.global_orient, r.body_pose, r.betas, r.transl))
            gaps.append(crop_loss - held)  # how much painting lowered the crop regression's loss
    margins, gaps = torch.stack(margins), torch.stack(gaps)  # 16 x 3
    # every view passes the margin; the drop sits just above the gap of sample 0's plain choice,
    # halfway to the next larger gap (or above all), so that choice is no longer eligible
    plain = margins.argmax(0)
    g0 = gaps[:, 0].sort().values
    at = int((g0 == gaps[plain[0], 0]).nonzero()[-1])
    drop = float((g0[at] + g0[at + 1]) / 2) if at + 1 < len(g0) else float(g0[-1]) + 1.0
    eligible = gaps > drop
    want = torch.where(eligible.any(0), margins.masked_fill(~eligible, -float("inf")).argmax(0),
                       -1)
    pipe = _with(pipeline, fill_margin=-1e9, fill_loss_drop=drop)
    _, view = pipe.fill_view(images, K, reg)
    assert view.tolist() == want.tolist() and int(view[0]) != int(plain[0])
    # the crops' feature map passed in is the one computed inside
    assert pipe.fill_view(images, K, reg, feats)[1].tolist() == want.tolist()
    # a drop of −inf leaves the plain rule
    assert _with(pipeline, fill_margin=-1e9, fill_loss_drop=-math.inf).fill_view(
        images, K, reg)[1].tolist() == plain.tolist()


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_fill_loss_drop_must_be_a_number_or_minus_inf(bad):
    with pytest.raises(ValueError, match="fill_loss_drop"):
        FitConfig(fill_loss_drop=bad)


def test_fill_view_off_by_margin_is_the_plain_fit(pipeline):
    images = torch.randn(2, 3, S, S)
    K = crop_intrinsics(2, focal=5000.0 * S / 320, crop_size=S)
    plain = _with(pipeline, fill_view=False)(images, K)
    out = _with(pipeline, fill_view=True, fill_margin=1e9)(images, K)
    assert out.view.tolist() == [-1, -1] and plain.view is None
    # the same crops, starts and features: the same fit to float32 rounding of one eager run
    torch.testing.assert_close(out.fit.joints_lsp, plain.fit.joints_lsp, rtol=0, atol=1e-6)
    torch.testing.assert_close(out.init.joints_lsp, plain.init.joints_lsp, rtol=0, atol=0)


def test_a_painted_view_is_fitted_in_that_view(pipeline):
    from nbf.fit.pipeline import FILL_SIDE

    images = torch.randn(2, 3, S, S)
    K = crop_intrinsics(2, focal=5000.0 * S / 320, crop_size=S)
    every = dict(fill_margin=-1e9, fill_loss_drop=-math.inf)  # every sample paints
    out = _with(pipeline, fill_view=True, **every)(images, K)
    assert (out.view >= 0).all()
    # the fit's features are the painted view's, the reported init the crop's regression
    side = round(FILL_SIDE * S)
    painted, _ = _with(pipeline, **every).fill_view(images, K, out.init)
    assert (painted == 0).flatten(1).sum(1).ge(3 * side * side).all()
    _, want = pipeline.regress(painted, K)
    torch.testing.assert_close(out.features, want, rtol=0, atol=0)
    torch.testing.assert_close(out.init.joints_lsp, pipeline.regress(images, K)[0].joints_lsp,
                               rtol=0, atol=0)


def test_the_pipeline_records_no_graph(pipeline):
    # nbf eval turns the outputs into numpy arrays: nothing may require grad
    images = torch.randn(1, 3, S, S)
    K = crop_intrinsics(1, focal=5000.0 * S / 320, crop_size=S)
    for pipe in (pipeline, _with(pipeline, flip_regression=True)):
        out = pipe(images, K, fit=False)
        assert not out.init.joints.requires_grad and not out.features.requires_grad
