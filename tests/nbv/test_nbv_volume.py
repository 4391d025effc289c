"""Neural Body Volume built from the template: placement, limbs, precisions, posing."""

import numpy as np
import pytest
import torch

from nbf.body import load_template
from nbf.body.rotations import axis_angle_to_matrix
from nbf.nbv import LIMB_NAMES, NeuralBodyVolume, posed_precisions
from nbf.nbv.limbs import LIMB_FLIP_PERMUTATION
from nbf.nbv.kernels import outward_normals
from nbf.nbv.volume import DEFAULT_INSET

# float32 positions of order 1 m: rounding after skinning stays under 1e-5 m; precisions are of
# order 1e3 m^-2, so their rounding is ~1e-4 relative to that scale (rtol 1e-5, atol 1e-2).
POS_TOL = 1e-5
PREC_RTOL, PREC_ATOL = 1e-5, 1e-2


@pytest.fixture(scope="module")
def bm():
    return load_template()


@pytest.fixture(scope="module")
def nbv(bm):
    return NeuralBodyVolume.from_body_model(bm, num_kernels=858)


def _args(B, seed=0, scale=0.4):
    g = torch.Generator().manual_seed(seed)
    return dict(betas=torch.randn(B, 10, generator=g),
                body_pose=scale * torch.randn(B, 69, generator=g))


def test_kernel_count_coverage_and_determinism(bm, nbv):
    assert nbv.num_kernels == 858 and nbv.kernel_vertex.unique().numel() == 858
    d = torch.cdist(bm.v_template.double(), nbv.rest_means.double()).min(1).values
    assert d.max() < 0.04  # every mesh vertex within 4 cm of a kernel (spacing ~5 cm)
    again = NeuralBodyVolume.from_body_model(bm, num_kernels=858)
    assert torch.equal(again.kernel_vertex, nbv.kernel_vertex)
    small = NeuralBodyVolume.from_body_model(bm, num_kernels=101)  # odd: one mid-plane kernel
    assert small.num_kernels == 101


def test_limbs_cover_all_nine_and_are_symmetric(nbv):
    counts = torch.bincount(nbv.kernel_limb, minlength=9)
    assert (counts > 10).all(), dict(zip(LIMB_NAMES, counts.tolist()))
    for i, j in enumerate(LIMB_FLIP_PERMUTATION):
        assert counts[i] == counts[j], (LIMB_NAMES[i], LIMB_NAMES[j])
    # kernels of left limbs sit at +x (the subject's left), right at -x
    x = nbv.rest_means[:, 0]
    for i, name in enumerate(LIMB_NAMES):
        sel = nbv.kernel_limb == i
        if name.startswith("left"):
            assert (x[sel] > 0).all(), name
        elif name.startswith("right"):
            assert (x[sel] < 0).all(), name


def test_flip_permutation_mirrors_kernels(nbv):
    fp = nbv.flip_permutation
    assert torch.equal(fp[fp], torch.arange(nbv.num_kernels))
    m = nbv.rest_means
    assert torch.allclose(m[fp] * torch.tensor([-1.0, 1.0, 1.0]), m, atol=1e-6)
    assert torch.equal(nbv.kernel_limb[fp], torch.tensor(LIMB_FLIP_PERMUTATION)[nbv.kernel_limb])


def test_adjacency_is_a_local_graph(nbv):
    e = nbv.adjacency
    assert (e[:, 0] < e[:, 1]).all()
    deg = torch.bincount(e.flatten(), minlength=nbv.num_kernels)
    # a surface graph: ~6 neighbours on average, at least one (a fingertip kernel may have one)
    assert (deg >= 1).all() and 4 < deg.float().mean() < 8
    length = (nbv.rest_means[e[:, 0]] - nbv.rest_means[e[:, 1]]).norm(dim=-1)
    assert length.max() < 0.2
    A = nbv.adjacency_matrix()
    assert torch.equal(A, A.T) and not A.diagonal().any()


def test_rest_precisions(bm, nbv):
    ev = torch.linalg.eigvalsh(nbv.rest_precisions.double())
    assert (ev > 0).all()
    sigma = (0.5 / ev).sqrt()
    assert 0.002 < sigma.min() and sigma.max() < 0.08  # a fraction of the spacing: mm to cm
    const = NeuralBodyVolume.from_body_model(bm, precision="constant")
    assert torch.equal(const.rest_precisions, 4000.0 * torch.eye(3).expand(858, 3, 3))
    flat = NeuralBodyVolume.from_body_model(bm, flatten=3.0, inset=0.0)
    ev_flat = torch.linalg.eigvalsh(flat.rest_precisions.double())
    # flattening scales the normal direction's precision by 9 and leaves the other two alone
    ratio = ev_flat[:, 2] / ev_flat[:, 0]
    assert torch.allclose(ratio, torch.full_like(ratio, 9.0), rtol=1e-4)
    with pytest.raises(ValueError, match="precision"):
        NeuralBodyVolume.from_body_model(bm, precision="bogus")


def test_rest_pose_returns_rest_kernels(nbv):
    out = nbv(betas=torch.zeros(1, 10))
    assert torch.allclose(out.means[0], nbv.rest_means, atol=POS_TOL)
    assert torch.allclose(out.precisions[0], nbv.rest_precisions, rtol=PREC_RTOL, atol=PREC_ATOL)


def test_kernels_follow_the_mesh(bm, nbv):
    args = _args(3, seed=4)
    on_surface = NeuralBodyVolume.from_body_model(bm, inset=0.0)
    out, body = on_surface(**args), bm(**args)
    assert torch.allclose(out.means, body.vertices[:, nbv.kernel_vertex], atol=POS_TOL)
    # the default kernels sit inside the surface by DEFAULT_INSET of their σ along the normal
    delta = (nbv.rest_means - on_surface.rest_means).double()
    n = delta / delta.norm(dim=-1, keepdim=True)
    sigma_n = (2.0 * torch.einsum("ni,nij,nj->n", n, nbv.rest_precisions.double(), n)) ** -0.5
    torch.testing.assert_close(delta.norm(dim=-1), DEFAULT_INSET * sigma_n, rtol=1e-4, atol=1e-6)
    normals = torch.from_numpy(outward_normals(bm.v_template.double().numpy(),
                                               bm.faces.numpy()))[nbv.kernel_vertex]
    assert ((n * normals).sum(-1) < -0.999).all()  # straight inward
    assert 0.003 < delta.norm(dim=-1).median() < 0.015  # millimetres to a centimetre
    assert torch.allclose(out.joints, body.joints, atol=POS_TOL)
    assert out.orientation_weights.shape == (3, 858, 4)


def test_global_rotation_rotates_means_rigidly_and_precisions_as_RARt(nbv):
    args = _args(2, seed=5)
    aa = torch.tensor([[0.4, 1.3, -0.2], [-2.5, 0.3, 0.9]])
    R = axis_angle_to_matrix(aa)
    a, b = nbv(**args), nbv(**args, global_orient=aa)
    root = a.joints[:, :1]
    assert torch.allclose(b.means, torch.einsum("bij,bnj->bni", R, a.means - root) + root,
                          atol=POS_TOL)
    RARt = R[:, None] @ a.precisions @ R[:, None].transpose(-1, -2)
    assert torch.allclose(b.precisions, RARt, rtol=PREC_RTOL, atol=PREC_ATOL)


def test_translation_moves_means_only(nbv):
    args = _args(2, seed=6)
    t = torch.tensor([[0.0, 0.2, 4.0], [1.0, -1.0, 2.0]])
    a, b = nbv(**args), nbv(**args, transl=t)
    assert torch.allclose(b.means, a.means + t[:, None], atol=POS_TOL)
    assert torch.allclose(b.joints, a.joints + t[:, None], atol=POS_TOL)
    assert torch.equal(b.precisions, a.precisions)
    # limb directions are differences of translated joints: float32 rounding only
    assert torch.allclose(b.orientation_weights, a.orientation_weights, atol=1e-5)


def test_posed_precisions_match_the_direct_sum():
    g = torch.Generator().manual_seed(7)
    N, J = 5, 4
    M = torch.randn(N, 3, 3, generator=g, dtype=torch.float64)
    rest = M @ M.transpose(-1, -2) + torch.eye(3, dtype=torch.float64)
    w = torch.rand(N, J, generator=g, dtype=torch.float64)
    w = w / w.sum(1, keepdim=True)
    R = axis_angle_to_matrix(torch.randn(2, J, 3, generator=g, dtype=torch.float64))
    direct = torch.einsum("nj,bjnxy->bnxy", w,
                          R[:, :, None] @ rest[None, None] @ R[:, :, None].transpose(-1, -2))
    assert torch.allclose(posed_precisions(rest, w, R), direct, atol=1e-12)


def test_kernel_joint_regressor(nbv):
    # fitted on random shapes: it must reproduce the exact joints on fresh shapes
    betas = torch.randn(4, 10, generator=torch.Generator().manual_seed(8))
    from nbf.body.lbs import blend_shapes
    means = nbv.rest_means + blend_shapes(betas, nbv.shapedirs)
    joints = nbv.joint_template + blend_shapes(betas, nbv.joint_shapedirs)
    est = torch.einsum("jn,bnc->bjc", nbv.joint_regressor, means)
    assert (est - joints).norm(dim=-1).max() < 0.01  # 1 cm


def test_camera_rotation_is_applied_to_the_limb_directions(nbv):
    args = _args(2, seed=9)
    R = axis_angle_to_matrix(torch.tensor([[0.0, 3.1, 0.0], [1.0, 0.0, 0.5]]))
    out = nbv(**args, camera_rotation=R)
    world = nbv(**args)
    assert torch.allclose(out.limb_directions,
                          torch.einsum("bij,blj->bli", R, world.limb_directions), atol=1e-6)
    cam_joints = torch.einsum("bij,bkj->bki", R, world.joints)
    assert torch.allclose(nbv.orientation_weights(cam_joints), out.orientation_weights, atol=1e-5)
    assert torch.equal(nbv.orientation_labels(world.joints, R), out.orientation_labels)


def test_an_asymmetric_user_mesh_gets_plain_fps(tmp_path):
    """A body file whose mesh is not mirror-symmetric still converts (partners are selves)."""
    from nbf.body import TEMPLATE_PATH, BodyModel
    from nbf.body.io import load_npz

    data = load_npz(TEMPLATE_PATH)
    v = data["v_template"].copy()
    v[v[:, 0] > 0, 0] *= 1.3  # widen the left half only: no mirror symmetry left
    data["v_template"] = v
    np.savez(tmp_path / "lopsided.npz", **data)
    bm = BodyModel.from_file(tmp_path / "lopsided.npz")
    nbv = NeuralBodyVolume.from_body_model(bm, num_kernels=50)
    assert torch.equal(nbv.flip_permutation, torch.arange(50))
    out = nbv(betas=torch.zeros(2, 10), body_pose=0.1 * torch.ones(2, 69))
    assert out.means.shape == (2, 50, 3) and torch.isfinite(out.precisions).all()


def test_from_settings_builds_the_recorded_volume(bm):
    # the settings dict a checkpoint records (nbf.train.config.NBVSettings as a dict)
    s = {"num_kernels": 60, "precision": "constant", "orientation_scheme": "release",
         "num_orientations": 3}
    got = NeuralBodyVolume.from_settings(bm, s)
    assert got.num_kernels == 60 and got.num_orientations == 3
    assert got.orientation.scheme == "release"
    # constant precision: the release's isotropic A for every kernel, centres on the vertices
    assert torch.equal(got.rest_precisions, got.rest_precisions[:1].expand_as(got.rest_precisions))
    assert torch.equal(got.rest_means, bm.v_template[got.kernel_vertex].float())


def test_sparse_skinning_equals_the_dense_blends(nbv):
    from nbf.body.lbs import skin_points
    from nbf.nbv.volume import posed_precisions_sparse, skin_points_sparse, sparse_skinning

    idx, w = nbv.skin_idx, nbv.skin_w
    # every nonzero weight kept, in its row, and nothing else
    dense = torch.zeros_like(nbv.skin_weights).scatter_add_(1, idx, w)
    assert torch.equal(dense, nbv.skin_weights) and idx.shape[1] <= 8
    g = torch.Generator().manual_seed(4)
    B, J = 2, nbv.skin_weights.shape[1]
    R = axis_angle_to_matrix(0.7 * torch.randn(B, J, 3, generator=g)).requires_grad_(True)
    T = torch.cat([torch.cat([R, torch.randn(B, J, 3, 1, generator=g)], -1),
                   torch.tensor([0.0, 0, 0, 1]).expand(B, J, 1, 4)], -2)
    pts = nbv.rest_means.expand(B, -1, -1)
    got = (skin_points_sparse(pts, idx, w, T),
           posed_precisions_sparse(nbv.rest_precisions, idx, w, R))
    ref = (skin_points(pts, nbv.skin_weights, T), posed_precisions(nbv.rest_precisions,
                                                                  nbv.skin_weights, R))
    assert torch.allclose(got[0], ref[0], atol=POS_TOL)
    assert torch.allclose(got[1], ref[1], rtol=PREC_RTOL, atol=PREC_ATOL)
    r = torch.randn(got[1].shape, generator=g)
    ga = torch.autograd.grad((got[0].sum() + (r * got[1]).sum()), R)[0]
    gb = torch.autograd.grad((ref[0].sum() + (r * ref[1]).sum()), R)[0]
    # sums over ~2,000 precisions of order 1e3 in another order: float32 rounding, relative to
    # the largest entry
    assert torch.allclose(ga, gb, rtol=1e-4, atol=1e-5 * gb.abs().max().item())
    # a row of weight zero everywhere still gets one (zero) entry
    i0, w0 = sparse_skinning(torch.zeros(3, 5))
    assert i0.shape == (3, 1) and not w0.any()


def test_compiled_posing_equals_eager(nbv):
    # traced, posing takes the levelled tree and the sparse skinning (products and sums)
    torch._dynamo.reset()
    args = _args(2, seed=3)
    eager = nbv(**args)
    traced = torch.compile(nbv, dynamic=False)(**args)
    assert torch.allclose(traced.means, eager.means, atol=POS_TOL)
    assert torch.allclose(traced.precisions, eager.precisions, rtol=PREC_RTOL, atol=PREC_ATOL)
    assert torch.allclose(traced.joints, eager.joints, atol=POS_TOL)
