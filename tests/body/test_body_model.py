"""BodyModel / LBS invariants and the shipped template's sanity."""

import os

import pytest
import torch

from nbf.body import TEMPLATE_PATH, constants as C, load_template
from nbf.body.lbs import forward_kinematics, kinematic_plan
from nbf.body.rotations import axis_angle_to_matrix, matrix_to_rot6d

# float32 positions of order 1 m: a handful of 3x3 products and 24-term blends keep the rounding
# error well under 1e-5 m (10 micrometres), far below any effect the tests look for (>= 1 mm).
POS_TOL = 1e-5


@pytest.fixture(scope="module")
def bm():
    return load_template()


def _pose(B, scale=0.4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, 10, generator=g), scale * torch.randn(B, 69, generator=g))


def test_rest_pose_returns_the_template(bm):
    out = bm()
    assert torch.allclose(out.vertices[0], bm.v_template, atol=POS_TOL)
    assert torch.allclose(out.joints[0], bm.J_regressor @ bm.v_template, atol=POS_TOL)
    eye = torch.eye(4).expand(24, 4, 4)
    assert torch.allclose(out.transforms[0], eye, atol=POS_TOL)


def test_global_rotation_is_rigid_about_the_root(bm):
    betas, pose = _pose(2)
    R = axis_angle_to_matrix(torch.tensor([[0.3, -1.1, 0.5], [2.0, 0.1, -0.4]]))
    a = bm(betas=betas, body_pose=pose)
    b = bm(betas=betas, body_pose=pose, global_orient=R)
    root = a.joints[:, :1]
    expected = torch.einsum("bij,bvj->bvi", R, a.vertices - root) + root
    assert torch.allclose(b.vertices, expected, atol=POS_TOL)
    assert torch.allclose(b.joints, torch.einsum("bij,bvj->bvi", R, a.joints - root) + root,
                          atol=POS_TOL)
    # axis-angle and matrix inputs agree
    c = bm(betas=betas, body_pose=pose.reshape(2, 23, 3), global_orient=torch.tensor(
        [[0.3, -1.1, 0.5], [2.0, 0.1, -0.4]]))
    assert torch.allclose(c.vertices, b.vertices, atol=POS_TOL)
    # ... and so do 6D inputs (first two columns of each matrix)
    body_R = axis_angle_to_matrix(pose.reshape(2, 23, 3))
    d = bm(betas=betas, body_pose=matrix_to_rot6d(body_R).reshape(2, 138),
           global_orient=matrix_to_rot6d(R))
    assert torch.allclose(d.vertices, b.vertices, atol=POS_TOL)


def test_translation_moves_everything_by_the_same_vector(bm):
    betas, pose = _pose(3, seed=1)
    t = torch.tensor([[0.1, -2.0, 5.0], [0.0, 0.0, 0.0], [-3.0, 1.0, 0.5]])
    a, b = bm(betas=betas, body_pose=pose), bm(betas=betas, body_pose=pose, transl=t)
    assert torch.allclose(b.vertices, a.vertices + t[:, None], atol=POS_TOL)
    assert torch.allclose(b.joints_lsp, a.joints_lsp + t[:, None], atol=POS_TOL)
    assert torch.allclose(b.transforms[..., :3, :3], a.transforms[..., :3, :3])
    assert torch.allclose(b.transforms[..., :3, 3], a.transforms[..., :3, 3] + t[:, None],
                          atol=POS_TOL)


def test_a_bent_knee_moves_only_the_leg_below_it(bm):
    pose = torch.zeros(1, 69)
    knee = C.SMPL_JOINT_NAMES.index("left_knee")
    pose[0, 3 * (knee - 1)] = 1.2  # flex about x
    a, b = bm(), bm(body_pose=pose)
    moved = (b.vertices - a.vertices).norm(dim=-1)[0] > 1e-3
    parts = bm.vertex_parts[moved].unique().tolist()
    below = {knee, C.SMPL_JOINT_NAMES.index("left_ankle"), C.SMPL_JOINT_NAMES.index("left_foot")}
    # vertices that moved belong to the calf/foot, or to the thigh where skinning blends
    assert set(parts) <= below | {C.SMPL_JOINT_NAMES.index("left_hip")}
    assert torch.allclose(b.joints[0, :knee + 1], a.joints[0, :knee + 1], atol=POS_TOL)
    assert (b.joints[0, 7] - a.joints[0, 7]).norm() > 0.2  # the ankle swings (~0.4 m calf)


def test_batch_of_one_broadcasts_and_bad_pose_raises(bm):
    betas, pose = _pose(4, seed=2)
    out = bm(betas=betas[:1], body_pose=pose)
    assert out.vertices.shape == (4, bm.num_vertices, 3)
    with pytest.raises(ValueError, match="body_pose"):
        bm(body_pose=torch.zeros(2, 60))


def test_forward_kinematics_chain_composes(bm):
    # joint 4 (left knee) world rotation = R0 R1 R4 along its chain
    g = torch.Generator().manual_seed(3)
    rot = axis_angle_to_matrix(0.5 * torch.randn(1, 24, 3, generator=g))
    rest = (bm.J_regressor @ bm.v_template)[None]
    _, T = forward_kinematics(rot, rest, bm.parents)
    assert torch.allclose(T[0, 4, :3, :3], rot[0, 0] @ rot[0, 1] @ rot[0, 4], atol=1e-6)


def _planned_against_chain(bm, fk):
    """Joints, transforms and their gradients from ``fk`` with the level plan, against the
    per-joint chain, on a random pose of the template (batch 3)."""
    g = torch.Generator().manual_seed(5)
    rest = (bm.J_regressor @ bm.v_template)[None].repeat(3, 1, 1)
    out = {}
    for planned in (False, True):
        rot = axis_angle_to_matrix(0.6 * torch.randn(3, 24, 3, generator=g.manual_seed(5)))
        rot.requires_grad_(True)
        if planned:
            j, T = fk(rot, rest, bm.parents, plan=kinematic_plan(bm.parents))
        else:
            j, T = forward_kinematics(rot, rest, bm.parents)  # eager, per joint
        w = torch.randn(T.shape, generator=g.manual_seed(6))  # a random linear read-out
        (j.square().sum() + (w * T).sum()).backward()
        out[planned] = (j, T, rot.grad)
    for a, b in zip(out[False], out[True]):
        # the same products of the same factors: float32 rounding only (a few ulps of
        # values of order 1 through 8 compositions)
        assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()


def test_levelled_forward_kinematics_equals_the_chain(bm, monkeypatch):
    order, parent_pos, inverse = kinematic_plan(bm.parents).tolist()
    assert sorted(order) == list(range(24)) and [order[i] for i in inverse] == list(range(24))
    # SMPL's tree: 9 depth levels, the root alone on the first and the hands on the last
    assert order[0] == 0 and order[-2:] == [22, 23]
    # the traced formulation (levels, products and sums), evaluated eagerly
    with monkeypatch.context() as m:
        m.setattr(torch.compiler, "is_compiling", lambda: True)
        _planned_against_chain(bm, forward_kinematics)
    with pytest.raises(ValueError, match="does not precede"):
        kinematic_plan([-1, 2, 0])
    with pytest.raises(ValueError, match="second root"):
        kinematic_plan([-1, 0, -1])


def test_levelled_forward_kinematics_compiled(bm):
    # traced, each level is written as products and sums for inductor to fuse
    torch._dynamo.reset()
    _planned_against_chain(bm, torch.compile(forward_kinematics, dynamic=False))


def test_template_sanity(bm):
    assert os.path.getsize(TEMPLATE_PATH) < 4 * 2**20  # "a few MB at most"
    V = bm.num_vertices
    assert 3000 <= V <= 8000 and bm.faces.max() < V and bm.faces.min() >= 0
    assert torch.allclose(bm.weights.sum(1), torch.ones(V), atol=1e-5)
    assert torch.allclose(bm.J_regressor.sum(1), torch.ones(24), atol=1e-4)
    meta = bm.metadata
    assert "NOT SMPL" in meta["derived_from"] and meta["versions"]["anny"] == "0.6.2"
    assert bm.num_shape_components >= 10 and meta["explained_variance_10"] > 0.99
    height = bm.v_template[:, 1].max() - bm.v_template[:, 1].min()
    assert 1.5 < height < 1.9
    # every SMPL part owns vertices; vertex_parts is the dominant skinning joint
    assert set(bm.vertex_parts.unique().tolist()) == set(range(24))
    out = bm(betas=torch.zeros(1, 10))
    assert out.joints_lsp.shape == (1, 14, 3) and out.joints_h36m.shape == (1, 17, 3)
    lsp = dict(zip(C.LSP_JOINT_NAMES, out.joints_lsp[0]))
    assert lsp["head_top"][1] > lsp["neck"][1] > lsp["left_hip"][1] > lsp["left_knee"][1]
    assert lsp["left_wrist"][0] > 0.5 > -0.5 > lsp["right_wrist"][0]  # T-pose, left at +x


def test_template_is_mirror_symmetric(bm):
    v = bm.v_template
    mirrored = v * torch.tensor([-1.0, 1.0, 1.0])
    # exact distances: cdist's matmul shortcut loses ~1e-4 m in float32
    d, idx = torch.cdist(mirrored, v, compute_mode="donot_use_mm_for_euclid_dist").min(1)
    assert d.max() < 1e-6
    flip = torch.tensor(C.SMPL_FLIP_PERMUTATION)
    assert torch.allclose(bm.weights[idx][:, flip], bm.weights, atol=1e-6)
    J = bm().joints[0]
    assert torch.allclose(J[flip] * torch.tensor([-1.0, 1.0, 1.0]), J, atol=1e-4)


def test_shape_changes_height_and_moves_joints(bm):
    betas = torch.zeros(2, 10)
    betas[1, 0] = 2.0
    out = bm(betas=betas)
    h = out.vertices[..., 1].amax(1) - out.vertices[..., 1].amin(1)
    assert (h[1] - h[0]).abs() > 0.05  # the first component is mostly stature
    assert (out.joints[1] - out.joints[0]).norm(dim=-1).max() > 0.02
