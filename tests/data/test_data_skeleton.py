"""Joint conventions, rotations, left/right flips and the pose sampler."""

import numpy as np
import pytest
import torch

from nbf.data import geometry as G
from nbf.data import skeleton as S
from nbf.data.pose_sampler import ANGLE_LIMITS_DEG, FAMILIES, PoseSampler, PoseSamplerConfig, \
    limits_array


def test_joint_tables():
    assert len(S.SMPL_JOINTS) == 24 and len(S.LSP_JOINTS) == 14
    assert S.SMPL_PARENTS[0] == -1 and all(p < i for i, p in enumerate(S.SMPL_PARENTS) if i)
    for perm, names in ((S.SMPL_FLIP_PERM, S.SMPL_JOINTS), (S.LSP_FLIP_PERM, S.LSP_JOINTS)):
        assert sorted(perm) == list(range(len(names)))
        assert np.array_equal(perm[perm], np.arange(len(names)))  # an involution
        for i, j in enumerate(perm):
            if "left" in names[i]:
                assert names[j] == names[i].replace("left", "right")
    assert S.SMPL_FLIP_PERM[S.SMPL_INDEX["left_elbow"]] == S.SMPL_INDEX["right_elbow"]
    # every joint but the root has limits
    assert set(ANGLE_LIMITS_DEG) == set(S.SMPL_JOINTS[1:])
    # the mmhuman3d subset stays inside its 190-keypoint convention
    assert max(S.HUMAN_DATA_INDEX.values()) < S.HUMAN_DATA_NUM_KEYPOINTS


def test_axis_angle_round_trip_including_pi():
    rng = np.random.default_rng(0)
    aa = rng.normal(size=(500, 3))
    aa *= rng.uniform(0, np.pi, (500, 1)) / np.linalg.norm(aa, axis=1, keepdims=True)
    aa = np.concatenate([aa, [[np.pi, 0, 0], [0, 0, -np.pi], [0, 0, 0], [1e-9, 0, 0]]])
    R = G.axis_angle_to_matrix(aa)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    R2 = G.axis_angle_to_matrix(G.matrix_to_axis_angle(R))
    assert np.abs(R - R2).max() < 1e-7  # float64; near π the axis read-out loses ~sqrt(eps)


def test_flip_pose_and_points_are_involutions():
    rng = np.random.default_rng(1)
    pose = rng.normal(0, 0.5, 72)
    assert np.allclose(S.flip_smpl_pose(S.flip_smpl_pose(pose)), pose)
    kp = np.concatenate([rng.uniform(0, 320, (14, 2)), np.ones((14, 1))], 1)
    assert np.allclose(S.flip_keypoints_2d(S.flip_keypoints_2d(kp, 320, S.LSP_FLIP_PERM), 320,
                                           S.LSP_FLIP_PERM), kp)
    pts = rng.normal(size=(24, 4))
    assert np.allclose(S.flip_points_3d(S.flip_points_3d(pts, S.SMPL_FLIP_PERM),
                                        S.SMPL_FLIP_PERM), pts)


def test_flipped_pose_mirrors_the_posed_body():
    """The mirrored pose on the (symmetric) template gives the mirrored joints."""
    body = pytest.importorskip("nbf.body").load_template()
    rng = np.random.default_rng(2)
    _, bp = PoseSampler().sample(rng)
    pose = np.concatenate([rng.normal(0, 0.6, 3), bp]).astype(np.float32)
    fp = S.flip_smpl_pose(pose).astype(np.float32)
    with torch.no_grad():
        j = body(global_orient=torch.from_numpy(pose[None, :3]),
                 body_pose=torch.from_numpy(pose[None, 3:])).joints[0].numpy()
        jf = body(global_orient=torch.from_numpy(fp[None, :3]),
                  body_pose=torch.from_numpy(fp[None, 3:])).joints[0].numpy()
    mirrored = S.flip_points_3d(j, S.SMPL_FLIP_PERM)
    # the template is mirror-symmetric (exact left/right vertex pairs), so only float32 LBS
    # round-off and the fitted regressor's symmetry residual remain: measured 0.3 mm
    assert np.abs(mirrored - jf).max() < 2e-3
    # and a wrong flip (no axis negation) is far off
    wrong = pose.reshape(24, 3)[S.SMPL_FLIP_PERM].reshape(-1).astype(np.float32)
    with torch.no_grad():
        jw = body(global_orient=torch.from_numpy(wrong[None, :3]),
                  body_pose=torch.from_numpy(wrong[None, 3:])).joints[0].numpy()
    assert np.abs(mirrored - jw).max() > 0.1


def test_pose_sampler_respects_limits_and_is_seeded():
    sampler = PoseSampler()
    lim = limits_array()
    seen = set()
    for i in range(300):
        name, e = sampler.sample_euler(np.random.default_rng([5, i]))
        seen.add(name)
        assert np.all(e >= lim[..., 0] - 1e-9) and np.all(e <= lim[..., 1] + 1e-9)
    assert seen == {n for n, _ in FAMILIES}
    a = sampler.sample(np.random.default_rng(3))[1]
    b = sampler.sample(np.random.default_rng(3))[1]
    c = sampler.sample(np.random.default_rng(4))[1]
    assert a.shape == (69,) and np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(ValueError):
        PoseSampler(PoseSamplerConfig(family_weights=(1.0, 2.0)))


def test_limit_table_signs_mean_what_the_docstring_says():
    """Hip flexion (−x) moves the knee forward (+z); knee flexion (+x) moves the ankle back."""
    body = pytest.importorskip("nbf.body").load_template()
    knee, ankle = S.SMPL_INDEX["left_knee"], S.SMPL_INDEX["left_ankle"]
    rest = body().joints[0].detach().numpy()

    def joints(name, euler_deg):
        bp = np.zeros((23, 3), np.float32)
        bp[S.SMPL_INDEX[name] - 1] = G.euler_xyz_to_axis_angle(np.deg2rad(euler_deg))
        with torch.no_grad():
            return body(body_pose=torch.from_numpy(bp.reshape(1, -1))).joints[0].numpy()

    assert joints("left_hip", [-60, 0, 0])[knee, 2] > rest[knee, 2] + 0.1
    assert joints("left_knee", [60, 0, 0])[ankle, 2] < rest[ankle, 2] - 0.1
    le = S.SMPL_INDEX["left_elbow"]
    assert joints("left_shoulder", [0, 0, -70])[le, 1] < rest[le, 1] - 0.15  # arm lowered
    assert joints("left_shoulder", [0, -70, 0])[le, 2] > rest[le, 2] + 0.15  # arm forward


def test_select_joints_zero_fills_missing_names():
    src = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3) + 1
    out = S.select_joints(src, ["neck", "left_hip", "nose"], S.LSP_JOINTS)
    assert out.shape == (2, 14, 3)
    assert np.array_equal(out[:, S.LSP_INDEX["left_hip"]], src[:, 1])
    assert np.array_equal(out[:, S.LSP_INDEX["neck"]], src[:, 0])
    assert (out[:, S.LSP_INDEX["head_top"]] == 0).all()  # absent: zero, i.e. not visible


def test_lsp_fallback_without_an_evaluation_regressor():
    from nbf.data.synth import lsp_from_smpl
    body = pytest.importorskip("nbf.body").load_template()
    with torch.no_grad():
        out = body()
    j, v = out.joints[0].numpy(), out.vertices[0].numpy()
    lsp = lsp_from_smpl(j, v, body.vertex_parts.numpy())
    assert np.allclose(lsp[S.LSP_INDEX["left_knee"]], j[S.SMPL_INDEX["left_knee"]])
    top = lsp[S.LSP_INDEX["head_top"]]
    assert top[1] == pytest.approx(v[:, 1].max(), abs=0.02)  # T-pose: the crown is highest
