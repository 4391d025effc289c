"""nbf.detect without mediapipe: the landmark adapter, boxes, the lift and the translation
solve on fake landmarks made from the body model itself (so the truth is known)."""

import math

import numpy as np
import pytest
import torch

from nbf import detect
from nbf.body import constants as BC
from nbf.body import load_template
from nbf.body.rotations import axis_angle_to_matrix
from nbf.detect import landmarks as L
from nbf.detect.lift import lift_pose, solve_translation


def _fake_landmarks(joints: np.ndarray) -> np.ndarray:
    """33 landmarks [33, 3] whose adapter output is ``joints`` at the named SMPL joints:
    each mapped landmark on its joint, the two ears on either side of the head joint, the
    two shoulders already on theirs (the neck is their mean); the rest far away."""
    lm = np.full((33, 3), 1e3)
    for j, idx in L.JOINT_MAP:
        if len(idx) == 1:
            lm[idx[0]] = joints[j]
    head = joints[BC.SMPL_JOINT_NAMES.index("head")]
    lm[L.BLAZEPOSE_NAMES.index("left_ear")] = head + [0.05, 0, 0][:joints.shape[1]]
    lm[L.BLAZEPOSE_NAMES.index("right_ear")] = head - [0.05, 0, 0][:joints.shape[1]]
    return lm


def test_joint_map_names_limbs_one_to_one_and_same_sides():
    names = {BC.SMPL_JOINT_NAMES[j]: [L.BLAZEPOSE_NAMES[i] for i in idx] for j, idx in L.JOINT_MAP}
    for side in ("left", "right"):
        for part in ("hip", "knee", "ankle", "shoulder", "elbow", "wrist"):
            assert names[f"{side}_{part}"] == [f"{side}_{part}"]
    assert names["neck"] == ["left_shoulder", "right_shoulder"]
    assert "pelvis" not in names and "left_hand" not in names


def test_smpl_keypoints_means_and_min_visibility():
    lm = np.zeros((33, 3))
    lm[:, 0] = np.arange(33) * 10.0
    lm[:, 1] = 5.0
    lm[:, 2] = np.linspace(0.1, 0.9, 33)
    kp = L.smpl_keypoints(lm)
    neck = BC.SMPL_JOINT_NAMES.index("neck")
    ls, rs = L.BLAZEPOSE_NAMES.index("left_shoulder"), L.BLAZEPOSE_NAMES.index("right_shoulder")
    assert kp[neck, 0] == pytest.approx((lm[ls, 0] + lm[rs, 0]) / 2)
    assert kp[neck, 2] == pytest.approx(min(lm[ls, 2], lm[rs, 2]))
    lk = BC.SMPL_JOINT_NAMES.index("left_knee")
    assert kp[lk, 0] == lm[L.BLAZEPOSE_NAMES.index("left_knee"), 0]
    unnamed = [j for j in range(24) if j not in L.SMPL_JOINTS_NAMED]
    assert np.all(kp[unnamed] == 0)
    # below min_visibility: confidence 0
    kp2 = L.smpl_keypoints(lm, min_visibility=0.5)
    assert kp2[lk, 2] == 0.0 or lm[L.BLAZEPOSE_NAMES.index("left_knee"), 2] >= 0.5
    with pytest.raises(ValueError, match=r"\[33, 3\]"):
        L.smpl_keypoints(np.zeros((17, 3)))


def test_landmark_box_pads_and_clips():
    lm = np.zeros((33, 3))
    lm[:, 0] = np.linspace(100, 200, 33)
    lm[:, 1] = np.linspace(50, 450, 33)
    x0, y0, x1, y1 = L.landmark_box(lm, 640, 480, pad=0.1)
    assert (x0, y0) == pytest.approx((60.0, 10.0))  # 0.1 × the 400 px extent each side
    assert (x1, y1) == pytest.approx((240.0, 480.0))  # clipped at the image's bottom
    lm[:, :2] = -50.0
    with pytest.raises(ValueError):
        L.landmark_box(lm, 640, 480)


@pytest.fixture(scope="module")
def body():
    return load_template()


def _pose(seed):
    g = torch.Generator().manual_seed(seed)
    bp = torch.zeros(1, 23, 3)
    for name, axis, lo, hi in (("left_knee", 0, 0.2, 1.2), ("right_knee", 0, 0.2, 1.2),
                               ("left_shoulder", 2, -0.9, 0.3), ("right_elbow", 1, 0.2, 1.2),
                               ("left_hip", 0, -0.9, 0.0)):
        bp[0, BC.SMPL_JOINT_NAMES.index(name) - 1, axis] = lo + (hi - lo) * torch.rand(1, generator=g)
    go = axis_angle_to_matrix(torch.tensor([[math.pi, 0.0, 0.0]])) @ \
        axis_angle_to_matrix(torch.tensor([[0.0, 0.4, 0.0]]))
    return go, axis_angle_to_matrix(bp)


@pytest.mark.parametrize("seed", [0, 1])
def test_lift_recovers_a_body_models_own_joints(body, seed):
    """Points made from the body model at a known pose: the lift puts the named joints back
    within 3 cm (RMS) where the rest pose is 10+ cm off. Not to 0: the adapter's neck is the
    shoulders' middle, which lies a few cm from SMPL's neck joint, and the priors pull
    (the named joints leave twists free, so the pose itself is not compared)."""
    go, bp = _pose(seed)
    J = body(global_orient=go, body_pose=bp).joints[0].numpy()
    idx, pts = L.smpl_points3d(_fake_landmarks(J))
    hips = [BC.SMPL_JOINT_NAMES.index(n) for n in ("left_hip", "right_hip")]
    pts = pts - J[hips].mean(0)  # BlazePose's origin: between the hips
    lift = lift_pose(body, torch.tensor(pts[None], dtype=torch.float32),
                     torch.ones(1, len(idx)))
    assert float(lift.residual[0]) < 0.03
    rest = torch.tensor(pts) - torch.tensor(pts[[list(idx).index(h) for h in hips]].mean(0))
    Jr = body(global_orient=go).joints[0, idx].double()
    Jr = Jr - Jr[[list(idx).index(h) for h in hips]].mean(0)
    assert float((Jr - rest).pow(2).sum(-1).mean().sqrt()) > 0.1


def test_solve_translation_exact_on_projected_points(body):
    go, bp = _pose(3)
    J = body(global_orient=go, body_pose=bp).joints
    t = torch.tensor([[0.3, -0.2, 12.0]])
    K = torch.tensor([[1500.0, 1500.0, 160.0, 150.0]], dtype=torch.float64)
    P = (J + t).double()
    uv = P[..., :2] / P[..., 2:] * K[:, None, :2] + K[:, None, 2:]
    kp = torch.cat([uv, torch.ones_like(uv[..., :1])], -1)
    kp[0, 5, 2] = 0.0  # a left-out joint changes nothing
    kp[0, 5, :2] += 500.0
    got = solve_translation(J, kp, K)
    # exact data: float64 least squares recovers t to ~1e-6 m, float32 joints limit it
    assert torch.allclose(got.double(), t.double(), atol=1e-3)


def test_hint_once_and_no_import_of_mediapipe(monkeypatch):
    import sys

    said = []
    monkeypatch.setattr(detect, "_hinted", [])
    detect.hint_once(said.append)
    detect.hint_once(said.append)
    assert said == [detect.HINT] and "nbf[real]" in said[0]
    assert "mediapipe" not in sys.modules or detect.available()
    monkeypatch.setattr(detect, "available", lambda: False)
    with pytest.raises(ImportError, match="nbf\\[real\\]"):
        detect.load_detector()
