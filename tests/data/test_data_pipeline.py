"""Crop / flip / rotation / occlusion invariants of the pipeline, and the AdvOcc grid."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nbf.data import (AugmentConfig, OcclusionConfig, Patch, PipelineConfig, ProceduralTextures,
                      advocc_grid_size, advocc_patch_size, advocc_positions)
from nbf.data.occlusion import visibility_after_occlusion
from nbf.data.pipeline import CropParams, crop_matrix, make_raw_sample, process
from nbf.data.skeleton import LSP_FLIP_PERM, SMPL_FLIP_PERM, flip_keypoints_2d
from nbf.data.textures import DTD_CATEGORIES, DTD_TEST_CATEGORIES, DTD_TRAIN_CATEGORIES


@pytest.fixture(scope="module")
def body():
    return pytest.importorskip("nbf.body").load_template()


def _raw(body, seed=0, size=(240, 320)):
    """A raw sample with consistent 3D/2D labels: the template posed in front of a camera."""
    from nbf.data.pose_sampler import PoseSampler
    rng = np.random.default_rng(seed)
    _, bp = PoseSampler().sample(rng)
    go = np.array([np.pi, 0, 0], np.float32) + rng.normal(0, 0.3, 3).astype(np.float32)
    betas = rng.normal(0, 1, 10).astype(np.float32)
    transl = np.array([0.1, -0.05, 6.0], np.float32)
    with torch.no_grad():
        out = body(betas=torch.from_numpy(betas)[None], global_orient=torch.from_numpy(go)[None],
                   body_pose=torch.from_numpy(bp)[None], transl=torch.from_numpy(transl)[None])
    j3 = out.joints[0].numpy()
    K = np.array([[500.0, 0, 150], [0, 520.0, 110], [0, 0, 1]])
    uv = j3 @ K.T
    j2 = np.concatenate([uv[:, :2] / uv[:, 2:], np.ones((24, 1))], 1)
    img = rng.integers(0, 255, size + (3,), dtype=np.uint8)
    lo, hi = j2[:, :2].min(0), j2[:, :2].max(0)
    return make_raw_sample(
        img, (lo + hi) / 2, float((hi - lo).max() * 1.2), keypoints2d=j2[:14].astype(np.float32),
        pose=np.concatenate([go, bp]), betas=betas, smpl_joints2d=j2.astype(np.float32),
        smpl_joints3d=np.concatenate([j3, np.ones((24, 1))], 1).astype(np.float32),
        transl=transl, focal=K[[0, 1], [0, 1]], principal_point=K[:2, 2])


def _forced(raw, rotation, flip, scale=1.0, size=64):
    """Process with fixed crop parameters by overriding the sampler."""
    import nbf.data.pipeline as P
    params = CropParams(tuple(raw["center"]), raw["box_size"] * scale, rotation, flip)
    orig = P.sample_crop_params
    P.sample_crop_params = lambda *a, **k: params
    try:
        return process(raw, PipelineConfig(crop_size=size, normalize=False))
    finally:
        P.sample_crop_params = orig


def test_flip_mirrors_the_crop_exactly(body):
    raw = _raw(body)
    a = _forced(raw, 17.0, False)
    b = _forced(raw, 17.0, True)
    # The flip is part of the one affine warp, so "exact" is up to OpenCV's fixed-point source
    # coordinates (1/32 px): the negated matrix row can round to the neighbouring step, which
    # moves a bilinear sample by at most 1/32 of the step between two source pixels (<= 8 of
    # 255 levels). Measured on an AVX-512 Intel CPU: bitwise equal with OpenCV 5.1; with 4.14
    # 1.4 % of the values differ, by at most 7 (4.10 and 4.11 differ too).
    d = np.abs(b["image"].astype(np.int16) - a["image"][:, ::-1].astype(np.int16))
    assert d.max() <= 8 and (d > 0).mean() < 0.05
    assert np.allclose(b["smpl_joints2d"], flip_keypoints_2d(a["smpl_joints2d"], 64,
                                                             SMPL_FLIP_PERM), atol=1e-4)
    assert np.allclose(b["keypoints2d"], flip_keypoints_2d(a["keypoints2d"], 64, LSP_FLIP_PERM),
                       atol=1e-4)


@pytest.mark.parametrize("rotation,flip,scale", [(0, False, 1), (25, False, 1.3), (-40, True, 0.8)])
def test_labels_stay_consistent_through_the_crop(body, rotation, flip, scale):
    raw = _raw(body, seed=3)
    s = _forced(raw, rotation, flip, scale, size=128)
    # (a) the crop camera projects the crop's 3D joints onto its 2D joints (float32 + float64
    # mixed: 1e-3 px)
    j3 = s["smpl_joints3d"][:, :3].astype(np.float64)
    uv = j3 @ s["K"].astype(np.float64).T
    assert np.allclose(uv[:, :2] / uv[:, 2:], s["smpl_joints2d"][:, :2], atol=1e-3)
    # (b) the crop's pose, betas and translation re-create its 3D joints with the body model;
    # a flip relies on the template's left/right symmetry (measured 0.3 mm), rotations are
    # exact up to float32 LBS round-off
    with torch.no_grad():
        out = body(betas=torch.from_numpy(s["betas"])[None],
                   global_orient=torch.from_numpy(s["pose"][:3])[None],
                   body_pose=torch.from_numpy(s["pose"][3:])[None],
                   transl=torch.from_numpy(s["transl"])[None])
    err = np.abs(out.joints[0].numpy() - s["smpl_joints3d"][:, :3]).max()
    assert err < (2e-3 if flip else 1e-4)


def test_joints_outside_the_crop_or_under_the_patch_are_invisible():
    kp = np.array([[10, 10, 1], [-3, 5, 1], [30, 30, 1], [63.4, 2, 1], [63.6, 2, 1]], np.float32)
    out = visibility_after_occlusion(kp, 64, 64, Patch(25, 25, 10))
    assert list(out[:, 2]) == [1, 0, 0, 1, 0]
    assert kp[2, 2] == 1  # input untouched


def test_occlusion_patch_in_the_pipeline(body):
    raw = _raw(body, seed=4)
    tex = ProceduralTextures()
    plain = process(raw, PipelineConfig(crop_size=96, normalize=False))
    j = plain["smpl_joints2d"][0, :2]
    patch = Patch(int(j[0]) - 10, int(j[1]) - 10, 20)
    occ = process(raw, PipelineConfig(crop_size=96, normalize=False), np.random.default_rng(0),
                  tex, patch)
    assert occ["smpl_joints2d"][0, 2] == 0 and plain["smpl_joints2d"][0, 2] == 1
    m = occ["occlusion_mask"].astype(bool)
    assert m.sum() == 400 and np.array_equal(occ["image"][~m], plain["image"][~m])
    assert not np.array_equal(occ["image"][m], plain["image"][m])
    with pytest.raises(ValueError, match="texture"):
        process(raw, PipelineConfig(crop_size=96), None, None, patch)
    # random patches, with probability 1
    cfg = PipelineConfig(crop_size=96, occlusion=OcclusionConfig(prob=1.0, size_range=(30, 30)))
    r = process(raw, cfg, np.random.default_rng(1), tex)
    assert r["occlusion_mask"].sum() > 0


def test_background_fill_and_determinism(body):
    raw = _raw(body, seed=5)
    aug = AugmentConfig(flip_prob=0.0, rotation_prob=0.0, scale_jitter=0.0, color_noise=0.0)
    cfg = PipelineConfig(crop_size=64, augment=aug, normalize=False)
    # a box far bigger than the image: most of the crop lies outside it
    raw = dict(raw, box_size=4 * raw["box_size"])
    black = process(raw, cfg, np.random.default_rng(0), None)
    filled = process(raw, cfg, np.random.default_rng(0), ProceduralTextures())
    outside = (black["image"] == 0).all(-1)
    assert outside.mean() > 0.3
    assert (filled["image"][outside] != 0).any(-1).mean() > 0.9
    full = PipelineConfig(crop_size=64, augment=AugmentConfig())
    a = process(raw, full, np.random.default_rng(7), ProceduralTextures())
    b = process(raw, full, np.random.default_rng(7), ProceduralTextures())
    c = process(raw, full, np.random.default_rng(8), ProceduralTextures())
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["image"], c["image"])


def test_crop_matrix_maps_the_box_onto_the_crop():
    m = crop_matrix(CropParams((100.0, 50.0), 40.0), 320)
    corners = np.array([[80 - 0.0, 30.0], [120.0, 70.0], [100.0, 50.0]])
    got = corners @ m[:, :2].T + m[:, 2]
    assert np.allclose(got, [[-0.5, -0.5], [319.5, 319.5], [159.5, 159.5]])
    mf = crop_matrix(CropParams((100.0, 50.0), 40.0, 0.0, True), 320)
    assert np.allclose(corners @ mf[:, :2].T + mf[:, 2], [[319.5, -0.5], [-0.5, 319.5],
                                                          [159.5, 159.5]])


def test_advocc_grid_counts():
    # n = ceil((224 - a) / 10 + 1): 20 x 20 for a = 40, 16 x 16 for a = 80 (docs/method.md §7)
    assert advocc_grid_size(40) == 20 and advocc_grid_size(80) == 16
    assert len(advocc_positions(40, 320)) == 400 and len(advocc_positions(80, 320)) == 256
    assert advocc_patch_size(40, 320) == 57 and advocc_patch_size(80, 320) == 114
    p = advocc_positions(40, 224)
    assert p[:, 0].max() == 190 and p[1, 0] == 10 and p[20, 1] == 10  # row-major, x fastest
    p320 = advocc_positions(80, 320)
    assert p320[:, 0].max() == round(150 * 320 / 224)
    # every position's patch overlaps the crop
    assert (p320 < 320).all() and (p320 >= 0).all()


def test_dtd_split():
    assert len(DTD_CATEGORIES) == 47 and len(set(DTD_CATEGORIES)) == 47
    assert len(DTD_TEST_CATEGORIES) == 20 and len(DTD_TRAIN_CATEGORIES) == 27
    assert not set(DTD_TEST_CATEGORIES) & set(DTD_TRAIN_CATEGORIES)
    assert set(DTD_TEST_CATEGORIES) | set(DTD_TRAIN_CATEGORIES) == set(DTD_CATEGORIES)


def test_dtd_folder_source(tmp_path):
    import cv2
    from nbf.data import DataFormatError, dtd_textures
    for c in DTD_CATEGORIES:
        (tmp_path / "images" / c).mkdir(parents=True)
    for c in DTD_TEST_CATEGORIES[:2]:
        cv2.imwrite(str(tmp_path / "images" / c / f"{c}_0001.jpg"),
                    np.full((50, 60, 3), 200, np.uint8))
    src = dtd_textures(tmp_path, "test")
    assert len(src) == 2
    assert src.sample(np.random.default_rng(0), 20, 30).shape == (20, 30, 3)
    with pytest.raises(DataFormatError, match="no images"):
        dtd_textures(tmp_path, "train")
    with pytest.raises(ValueError):
        dtd_textures(tmp_path, "val")


def test_normalization_round_trip():
    from nbf.data.pipeline import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, denormalize_image, \
        normalize_image
    img = np.random.default_rng(0).integers(0, 256, (8, 9, 3), dtype=np.uint8)
    chw = normalize_image(img)
    assert chw.shape == (3, 8, 9) and chw.dtype == np.float32
    # channel 0 is red = BGR's last channel (float32: 1e-6)
    assert np.allclose(chw[0], (img[..., 2] / 255.0 - IMAGENET_MEAN_RGB[0]) / IMAGENET_STD_RGB[0],
                       atol=1e-6)
    assert np.array_equal(denormalize_image(chw), img)


def test_advocc_patches_share_one_texture_per_image(tmp_path):
    import cv2
    from nbf.data import BodyDataset, advocc_patches, load_spin_npz
    img = np.random.default_rng(0).integers(0, 255, (200, 200, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    part = np.zeros((1, 24, 3), np.float32)
    part[0, :14] = [100, 100, 1]
    np.savez(tmp_path / "a.npz", imgname=np.array(["a.png"]), center=np.array([[100.0, 100.0]]),
             scale=np.array([1.0]), part=part)
    patches = advocc_patches(40, 320)
    assert len(patches) == 400 and patches[0].size == 57
    ds = BodyDataset(load_spin_npz(tmp_path / "a.npz"), PipelineConfig(normalize=False),
                     textures=ProceduralTextures(), seed=3)
    a, b = ds.get(0, patches[21]), ds.get(0, patches[42])
    pa, pb = patches[21], patches[42]
    crop_a = a["image"].numpy()[pa.y:pa.y + 57, pa.x:pa.x + 57]
    crop_b = b["image"].numpy()[pb.y:pb.y + 57, pb.x:pb.x + 57]
    assert np.array_equal(crop_a, crop_b)
    # the centre patch (over the joints at (160, 160) in the crop) hides all 14 joints
    centre = min(patches, key=lambda p: abs(p.x + 28 - 160) + abs(p.y + 28 - 160))
    assert ds.get(0, centre)["keypoints2d"][:, 2].sum() == 0


@settings(max_examples=60, deadline=None)
@given(rotation=st.floats(-60, 60), flip=st.booleans(), box=st.floats(40, 400),
       cx=st.floats(0, 640), cy=st.floats(0, 480), fx=st.floats(300, 3000),
       aspect=st.floats(0.9, 1.1), seed=st.integers(0, 2**16))
def test_crop_camera_property(rotation, flip, box, cx, cy, fx, aspect, seed):
    """For any crop, K' (L X) projects to m (K X): the crop camera is exact, even with
    fx ≠ fy (then K' carries skew terms)."""
    from nbf.data.pipeline import _camera, _rot3
    rng = np.random.default_rng(seed)
    X = rng.normal(0, 0.5, (10, 3)) + [0, 0, 5]
    raw = {"focal": np.array([fx, fx * aspect]), "principal_point": np.array([320.0, 240.0])}
    params = CropParams((cx, cy), box, rotation, flip)
    m = crop_matrix(params, 128)
    K = np.array([[fx, 0, 320.0], [0, fx * aspect, 240.0], [0, 0, 1]])
    uv = X @ K.T
    want = (uv[:, :2] / uv[:, 2:]) @ m[:, :2].T + m[:, 2]
    Xc = X @ _rot3(rotation, flip).T
    uvc = Xc @ _camera(raw, m, params).astype(np.float64).T
    # K' is stored in float32: relative 1e-7 of coordinates up to ~1e4 px → 1e-2 px worst case
    assert np.allclose(uvc[:, :2] / uvc[:, 2:], want, atol=2e-2)
    assert np.allclose(Xc[:, 2], X[:, 2])  # depth is untouched by in-plane rotation and flip


def test_random_patch_placement():
    from nbf.data.occlusion import random_patch

    S, n = 320, 4000
    uni = [random_patch(np.random.default_rng(i), S, (50, 50)) for i in range(n)]
    cen = [random_patch(np.random.default_rng(i), S, (50, 50), "centre") for i in range(n)]
    cu = np.array([[p.x + 25, p.y + 25] for p in uni], float)
    cc = np.array([[p.x + 25, p.y + 25] for p in cen], float)
    # uniform on [0, 320]: sd 320 / sqrt(12) = 92.4; centre: normal sd 53.3 clipped (the clip
    # trims 0.3 % of draws); with 4,000 draws the sample sd is within ~3 % of its value
    assert np.all((cu >= 0) & (cu <= S)) and np.all((cc >= 0) & (cc <= S))
    assert abs(cu.std(0) - 92.4).max() < 5 and abs(cc.std(0) - 53.3).max() < 3
    assert abs(cc.mean(0) - 160).max() < 4  # the mean's standard error is 0.84 px
    # the share of centres within 80 px of the crop's centre: 1.5 sd, 87 % in each axis
    near = (np.abs(cc - 160) < 80).all(1).mean()
    assert 0.72 < near < 0.80 and (np.abs(cu - 160) < 80).all(1).mean() < 0.3
    with pytest.raises(ValueError, match="placement"):
        random_patch(np.random.default_rng(0), S, (50, 50), "joints")


def test_torso_patch_placement_follows_the_crops_joints():
    from nbf.data.occlusion import random_patch

    S, n = 320, 4000
    kp = np.zeros((14, 3))
    kp[2, :2], kp[3, :2], kp[12, :2] = (150, 200), (170, 200), (160, 120)  # hips, neck
    ps = [random_patch(np.random.default_rng(i), S, (50, 50), "torso", kp) for i in range(n)]
    c = np.array([[p.x + 25, p.y + 25] for p in ps], float)
    # pelvis (160, 200), torso 80 px up: along it t·80 with t uniform (sd 80 / sqrt(12) = 23.1)
    # plus the jitter (sd 0.25 · 80 = 20): sd 30.5; across it the jitter alone, 20. Sample sds
    # of 4,000 draws are within ~3 %; the means' standard errors are under 0.5 px
    assert abs(c.mean(0) - (160, 160)).max() < 2
    assert abs(c[:, 0].std() - 20.0) < 1.5 and abs(c[:, 1].std() - 30.5) < 1.5
    # a turned crop turns the placement with it: the torso along x
    kp2 = kp.copy()
    kp2[2, :2], kp2[3, :2], kp2[12, :2] = (100, 150), (100, 170), (180, 160)
    c2 = np.array([[p.x + 25, p.y + 25] for p in (
        random_patch(np.random.default_rng(i), S, (50, 50), "torso", kp2) for i in range(n))])
    assert abs(c2.mean(0) - (140, 160)).max() < 2 and abs(c2[:, 0].std() - 30.5) < 1.5
    with pytest.raises(ValueError, match="keypoints"):
        random_patch(np.random.default_rng(0), S, (50, 50), "torso")

