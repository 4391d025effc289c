"""The inference pipeline: network → regression init → fitting, on a random small network."""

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
    cfg = FitConfig(stages=(Stage(3, ("global_orient", "transl")),
                            Stage(3, ("global_orient", "body_pose"))), cuda_graph=False)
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
