"""Camera helpers: hand-computed cases, round trips, the feature-map pixel convention against an
average-pooled image, and the 180° flip against the posed template (numpy references)."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from nbf import camera as cam
from nbf.body import load_template
from nbf.body.rotations import axis_angle_to_matrix
from nbf.data.pipeline import CropParams, _camera, crop_matrix
from nbf.data.skeleton import SMPL_FLIP_PERM, flip_smpl_pose
from nbf.nbv import NeuralBodyVolume

# float32 of O(1) values: a few ulp, 1e-6 relative; positions of order 1 m after skinning stay
# under 1e-5 m.
RTOL32 = 1e-6
POS_TOL = 1e-5


def _project(points, intr):
    """Pinhole projection, points [B, P, 3], intrinsics [B, 4] → [B, P, 2] (the module's model,
    written out once more here)."""
    fx, fy, cx, cy = intr.unbind(-1)
    x, y, z = points.unbind(-1)
    return torch.stack([fx[:, None] * x / z + cx[:, None], fy[:, None] * y / z + cy[:, None]], -1)


# ---------------------------------------------------------------------------- weak perspective


def test_weak_perspective_hand_cases():
    c = torch.tensor([[1.0, 0.1, -0.2], [0.5, 0.0, 0.0]])
    t = cam.weak_perspective_to_translation(c)
    # t_z = 2 · 5000 / (320 · s): 31.25 m at s = 1, twice that at s = 1/2
    assert torch.allclose(t, torch.tensor([[0.1, -0.2, 31.25], [0.0, 0.0, 62.5]]), rtol=RTOL32)
    t2 = cam.weak_perspective_to_translation(c, focal=1000.0, crop_size=200)
    assert torch.allclose(t2[:, 2], torch.tensor([10.0, 20.0]), rtol=RTOL32)


def test_weak_perspective_round_trip_and_gradient():
    g = torch.Generator().manual_seed(0)
    c = torch.cat([0.5 + torch.rand(6, 1, generator=g), torch.randn(6, 2, generator=g)], 1)
    c = c.double().requires_grad_()
    t = cam.weak_perspective_to_translation(c)
    assert t.dtype == torch.float64
    assert torch.allclose(cam.translation_to_weak_perspective(t), c, rtol=1e-12)
    assert torch.autograd.gradcheck(cam.weak_perspective_to_translation, (c,))
    assert torch.autograd.gradcheck(lambda x: cam.translation_to_weak_perspective(x, 800.0, 100), (t.detach().requires_grad_(),))


def test_weak_perspective_matches_the_pinhole_on_the_body_plane():
    # A point at the depth of the translation (Z = 0 in body-centred axes) projects through the
    # crop camera exactly where the weak-perspective camera puts it: u = S/2 · s (X + tx) + (S−1)/2.
    S, f = 320, 5000.0
    c = torch.tensor([[0.8, 0.05, -0.1]], dtype=torch.float64)
    t = cam.weak_perspective_to_translation(c, f, S)
    X = torch.tensor([[[0.3, -0.6, 0.0], [-0.2, 0.4, 0.0]]], dtype=torch.float64)
    uv = _project(X + t[:, None], cam.crop_intrinsics(1, f, S, torch.float64))
    expect = S / 2 * c[:, None, 0:1] * (X[..., :2] + c[:, None, 1:]) + (S - 1) / 2
    assert torch.allclose(uv, expect, rtol=1e-12)


def test_bad_camera_arguments_raise():
    with pytest.raises(ValueError, match="cam"):
        cam.weak_perspective_to_translation(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="focal"):
        cam.weak_perspective_to_translation(torch.ones(2, 3), focal=0.0)
    with pytest.raises(ValueError, match="transl"):
        cam.translation_to_weak_perspective(torch.ones(3))
    with pytest.raises(ValueError, match="stride"):
        cam.feature_map_intrinsics(torch.ones(1, 4), stride=-1)
    with pytest.raises(ValueError, match="body_pose"):
        cam.mirror_pose(torch.eye(3).expand(1, 24, 3, 3))


# ---------------------------------------------------------------------------- intrinsics


def test_intrinsics_from_matrix_hand_case_and_check():
    K = torch.tensor([[[500.0, 0.0, 100.0], [0.0, 400.0, 80.0], [0.0, 0.0, 1.0]]])
    assert torch.equal(cam.intrinsics_from_matrix(K), torch.tensor([[500.0, 400.0, 100.0, 80.0]]))
    skewed = K.clone()
    skewed[0, 0, 1] = 3.0
    with pytest.raises(ValueError, match="pinhole"):
        cam.intrinsics_from_matrix(skewed)
    assert cam.intrinsics_from_matrix(skewed, check=False)[0, 0] == 500.0


def test_intrinsics_of_the_pipeline_crop_camera_project_like_its_matrix():
    # The data pipeline's crop camera (rotated and flipped crop, fx = fy) passes the check, and
    # its intrinsics project like the full matrix.
    raw = dict(focal=np.array([1200.0, 1200.0]), principal_point=np.array([640.0, 360.0]))
    params = CropParams(center=(610.0, 300.0), box_size=420.0, rotation=25.0, flip=True)
    K = torch.from_numpy(_camera(raw, crop_matrix(params, 320), params))[None]
    intr = cam.intrinsics_from_matrix(K)
    X = torch.tensor([[[0.2, -0.3, 4.0], [-0.4, 0.5, 6.0]]])
    h = X @ K[0].T
    assert torch.allclose(_project(X, intr), h[..., :2] / h[..., 2:], rtol=1e-5)


def test_feature_map_intrinsics_hand_cases():
    intr = torch.tensor([[500.0, 500.0, 159.5, 159.5], [400.0, 300.0, 0.0, -0.5]])
    out = cam.feature_map_intrinsics(intr, stride=4)
    # the 320-px crop's centre is the 80-px map's centre (79/2); crop pixel 0 sits 3/8 of a
    # feature pixel left of feature pixel 0's centre; the crop's edge −½ is the map's edge −½
    assert torch.equal(out, torch.tensor([[125.0, 125.0, 39.5, 39.5], [100.0, 75.0, -0.375, -0.5]]))


@pytest.mark.parametrize("stride", [4, 2])
def test_feature_map_intrinsics_track_an_average_pooled_blob(stride):
    # A Gaussian blob drawn at the crop pixel where a 3D point projects; after average pooling
    # by the stride, the blob's centroid sits where the feature-map intrinsics project the point.
    S = 320
    intr = torch.tensor([[1100.0, 1000.0, 150.3, 171.2]], dtype=torch.float64)
    X = torch.tensor([[[0.11, -0.07, 5.0]]], dtype=torch.float64)
    u, v = _project(X, intr)[0, 0]
    jj, ii = torch.meshgrid(torch.arange(S, dtype=torch.float64), torch.arange(S, dtype=torch.float64), indexing="xy")
    sigma = 7.0  # wide enough that the blob's mass is spread evenly over each pooling block
    blob = torch.exp(-((jj - u) ** 2 + (ii - v) ** 2) / (2 * sigma**2))
    pooled = F.avg_pool2d(blob[None, None], stride)[0, 0]
    h = S // stride
    gj, gi = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(h, dtype=torch.float64), indexing="xy")
    centroid = torch.stack([(gj * pooled).sum(), (gi * pooled).sum()]) / pooled.sum()
    predicted = _project(X, cam.feature_map_intrinsics(intr, stride))[0, 0]
    # the convention's offset is (stride − 1)/(2 stride) of a feature pixel (0.375 at stride 4):
    # 1e-4 separates it from the naive c / stride by three orders of magnitude
    assert torch.allclose(centroid, predicted, atol=1e-4), (centroid, predicted)
    naive = _project(X, torch.cat([intr[:, :2], intr[:, 2:]], 1) / stride)[0, 0]
    assert (centroid - naive).abs().min() > 0.1


def test_crop_intrinsics_dtype_and_device():
    out = cam.crop_intrinsics(3, dtype=torch.float64, device="meta")
    assert out.shape == (3, 4) and out.dtype == torch.float64 and out.device.type == "meta"
    assert torch.equal(cam.crop_intrinsics(1), torch.tensor([[5000.0, 5000.0, 159.5, 159.5]]))


# ---------------------------------------------------------------------------- mirror and flip


def _random_pose(B, seed, scale=0.5):
    g = torch.Generator().manual_seed(seed)
    aa = scale * torch.randn(B, 24, 3, generator=g)
    aa[:, 0] = torch.tensor([math.pi, 0.0, 0.0]) + 0.3 * torch.randn(B, 3, generator=g)
    transl = torch.tensor([0.1, -0.2, 6.0]) + 0.1 * torch.randn(B, 3, generator=g)
    return aa, transl


def test_mirror_pose_matches_the_axis_angle_flip_of_the_data_pipeline():
    aa, _ = _random_pose(3, 1)
    flipped = torch.from_numpy(flip_smpl_pose(aa.reshape(3, 72).numpy())).reshape(3, 24, 3)
    R = cam.mirror_pose(axis_angle_to_matrix(aa[:, 1:]))
    assert torch.allclose(R, axis_angle_to_matrix(flipped[:, 1:]), atol=1e-6)
    assert torch.equal(cam.mirror_pose(R), axis_angle_to_matrix(aa[:, 1:]))  # exact: signs only


@pytest.fixture(scope="module")
def bm():
    return load_template()


def _pose_flip(bm, aa, transl, betas=None, rest_root=False):
    go, bp = axis_angle_to_matrix(aa[:, 0]), axis_angle_to_matrix(aa[:, 1:])
    before = bm(betas=betas, global_orient=go, body_pose=bp, transl=transl)
    rr = before.rest_joints[:, 0] if rest_root else None
    return before, cam.flip_180(go, bp, transl, before.joints[:, 0], rr), (go, bp)


def test_flip_180_twice_is_the_identity(bm):
    aa, transl = _random_pose(4, 2)
    before, (go, bp, t), (go0, bp0) = _pose_flip(bm, aa, transl)
    root = bm(global_orient=go, body_pose=bp, transl=t).joints[:, 0]
    go2, bp2, t2 = cam.flip_180(go, bp, t, root)
    # rotations change by signs only, the translation not at all: bit for bit
    assert torch.equal(go2, go0) and torch.equal(bp2, bp0) and torch.equal(t2, transl)
    go3, bp3, t3 = cam.flip_180(go, bp, t, root, before.rest_joints[:, 0])
    assert torch.equal(go3, go0) and torch.allclose(t3, transl, atol=1e-6)
    assert torch.allclose(go @ go.transpose(-1, -2), torch.eye(3).expand(4, 3, 3), atol=1e-6)
    assert torch.allclose(torch.linalg.det(go), torch.ones(4), atol=1e-6)  # still a rotation


@pytest.mark.parametrize("rest_root", [False, True])
def test_flip_180_turns_the_posed_template_about_its_root(bm, rest_root):
    aa, transl = _random_pose(3, 3)
    before, (go, bp, t), _ = _pose_flip(bm, aa, transl, rest_root=rest_root)
    after = bm(global_orient=go, body_pose=bp, transl=t)
    J = before.joints.double().numpy()
    root = J[:, :1]
    # numpy reference: 180° about the camera's y axis through the root, then the left/right
    # mirror (x ↦ −x about the root, labels swapped: the mirror of a joint is its partner)
    Ry = np.diag([-1.0, 1.0, -1.0])
    mirror = np.diag([-1.0, 1.0, 1.0])
    ref = ((J - root) @ (Ry @ mirror).T + root)[:, SMPL_FLIP_PERM]
    # The template's rest joints are mirror-symmetric only to ~2e-5 m (elbows, measured here);
    # a posed joint sums the rotated bones along its chain, each carrying that asymmetry once
    # from each side: allow twice the largest plus float32 skinning rounding.
    tol = 2 * _rest_asymmetry(bm) + POS_TOL
    assert np.abs(after.joints.double().numpy() - ref).max() < tol
    assert torch.allclose(after.joints[:, 0], before.joints[:, 0], atol=POS_TOL)  # root stays put
    # the silhouette's frame: image-plane offsets from the root are those of the partners
    assert np.abs((after.joints.numpy() - root)[..., :2] - (J - root)[:, SMPL_FLIP_PERM, :2]).max() < tol


def _rest_asymmetry(bm):
    """Largest distance between a rest joint and its mirrored partner (m)."""
    j = bm().rest_joints[0].double().numpy()
    return float(np.abs(j[SMPL_FLIP_PERM] * np.array([-1.0, 1.0, 1.0]) - j).max())


def test_flip_180_moves_every_kernel_of_the_volume_to_its_mirror(bm):
    nbv = NeuralBodyVolume.from_body_model(bm, num_kernels=200)
    aa, transl = _random_pose(2, 4)
    go, bp = axis_angle_to_matrix(aa[:, 0]), axis_angle_to_matrix(aa[:, 1:])
    before = nbv(global_orient=go, body_pose=bp, transl=transl)
    fgo, fbp, ft = cam.flip_180(go, bp, transl, before.joints[:, 0])
    after = nbv(global_orient=fgo, body_pose=fbp, transl=ft)
    M = before.means.double().numpy()
    root = before.joints[:, :1].double().numpy()
    ref = ((M - root) * np.array([1.0, 1.0, -1.0]) + root)[:, nbv.flip_permutation.numpy()]
    assert np.abs(after.means.double().numpy() - ref).max() < 5e-5


def test_flip_180_keeps_dtype_device_and_gradients():
    go = torch.eye(3, dtype=torch.float64).expand(2, 3, 3).clone().requires_grad_()
    bp = torch.eye(3, dtype=torch.float64).expand(2, 23, 3, 3).clone().requires_grad_()
    t = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    out = cam.flip_180(go, bp, t, t + 1.0, torch.ones(2, 3, dtype=torch.float64))
    assert all(o.dtype == torch.float64 for o in out)
    sum(o.sum() for o in out).backward()
    assert go.grad is not None and bp.grad is not None and t.grad is not None
    meta = cam.flip_180(*(x.detach().to("meta") for x in (go, bp, t, t)))
    assert all(o.device.type == "meta" for o in meta)
