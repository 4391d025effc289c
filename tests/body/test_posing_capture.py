"""Capture-safe posing: ``BodyModel.forward`` and ``NeuralBodyVolume.forward`` build no tensor
from host data and read no value back, and give the same bits as the code they replace.

How "nothing syncs" is shown on a machine without a GPU (``find_host_traffic``): the models and
their inputs are moved to the ``meta`` device, where tensors have no values, and forward and
backward (alone, and in a whole fitting step with the renderer's registered meta kernels) run
under two interposers.

* On ``meta`` any op that reads a value — ``.item()``, ``bool(t)``, ``nonzero``, a boolean-mask
  write — raises, so a device→host sync cannot hide: the run itself is the proof.
* Host data can reach the device only through a tensor made from Python or numpy data
  (``torch.tensor`` / ``as_tensor`` / ``from_numpy``), an index built from a Python list (or a CPU
  tensor), or a CPU tensor passed to an op. The first two are Python-level calls, seen by a
  ``TorchFunctionMode``; the third is seen by a ``TorchDispatchMode`` as a non-meta argument.
  (``meta`` alone would not do: ``x[:, [1, 2]]`` turns its list into an index on the tensor's
  own device below the dispatcher, which on CUDA is a host→device copy.)

``torch.compile(fullgraph=True)`` would prove less: it folds such lists into graph constants,
so the eager path it replaces may still copy. On the GPU, ``tests/nbv/test_nbv_graph_cuda.py``
captures the step in a CUDA graph, which fails on any sync or pageable copy.
"""

import copy

import pytest
import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

import nbf_ext
from nbf import camera
from nbf.body import constants as C
from nbf.body import load_template
from nbf.body.lbs import blend_shapes, pose_features, rigid_transform, skin_points, vertices_to_joints
from nbf.body.model import pose_to_rotmats
from nbf.body.rotations import axis_angle_to_matrix, matrix_to_rot6d
from nbf.nbv import NeuralBodyVolume, OrientationConfig, posed_precisions
from nbf.nbv.limbs import LIMB_JOINTS
from nbf.nbv.orientation import (RELEASE_THRESHOLD, limb_orientation_labels,
                                 limb_orientation_weights, paper_bin_directions)

_FACTORIES = {torch.tensor, torch.as_tensor, torch.asarray, torch.from_numpy}
_VALUE_READS = {"item", "tolist", "numpy", "cpu", "__bool__", "__int__", "__float__", "__index__"}


class _PythonLevel(TorchFunctionMode):
    def __init__(self, found):
        super().__init__()
        self.found = found

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", str(func))
        if func in _FACTORIES:
            self.found.append(f"tensor from host data: torch.{name}")
        if name in _VALUE_READS:
            self.found.append(f"value read back: Tensor.{name}")
        if name in ("__getitem__", "__setitem__"):
            idx = args[1] if isinstance(args[1], tuple) else (args[1],)
            for i in idx:
                if isinstance(i, list) or (isinstance(i, torch.Tensor) and i.device.type == "cpu"):
                    self.found.append(f"index from host data in Tensor.{name}")
        return func(*args, **(kwargs or {}))


class _DispatchLevel(TorchDispatchMode):
    def __init__(self, found):
        super().__init__()
        self.found = found

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        flat, _ = tree_flatten((args, kwargs))
        if any(isinstance(t, torch.Tensor) and t.device.type != "meta" for t in flat):
            self.found.append(f"host tensor passed to {func}")
        return func(*args, **(kwargs or {}))


def find_host_traffic(fn, *args, **kwargs):
    """Run fn on meta tensors; return the host→device traffic it would cause (a list of
    findings, empty when none) and its result."""
    found = []
    with _PythonLevel(found), _DispatchLevel(found):
        out = fn(*args, **kwargs)
    return found, out


# ---------------------------------------------------------------------------- the old code path
# A frozen copy of the posing code before it became capture-safe (same maths, same op order),
# the reference for the bit-for-bit comparison.


def _old_forward_kinematics(rot_mats, rest_joints, parents):
    B, J = rot_mats.shape[:2]
    rel = rest_joints.clone()
    par = torch.as_tensor([max(p, 0) for p in parents], device=rest_joints.device)
    rel[:, 1:] = rest_joints[:, 1:] - rest_joints[:, par[1:]]
    local = rigid_transform(rot_mats, rel)
    chain = [local[:, 0]]
    for j in range(1, J):
        chain.append(chain[parents[j]] @ local[:, j])
    world = torch.stack(chain, dim=1)
    posed_joints = world[..., :3, 3]
    t = posed_joints - (world[..., :3, :3] @ rest_joints[..., None])[..., 0]
    return posed_joints, rigid_transform(world[..., :3, :3], t)


def _old_rotmats(go, bp, B):
    return torch.cat([pose_to_rotmats(go, 1, "global_orient").expand(B, -1, -1, -1),
                      pose_to_rotmats(bp, C.NUM_BODY_JOINTS, "body_pose").expand(B, -1, -1, -1)], 1)


def _old_body_forward(m, betas, go, bp, transl, B):
    rot = _old_rotmats(go, bp, B)
    v_shaped = m.v_template[None] + blend_shapes(betas.expand(B, -1), m.shapedirs)
    rest_joints = vertices_to_joints(m.J_regressor, v_shaped)
    v_posed = v_shaped
    if m.posedirs is not None:
        v_posed = v_shaped + (pose_features(rot) @ m.posedirs).reshape(v_shaped.shape)
    joints, T = _old_forward_kinematics(rot, rest_joints, m.parents)
    vertices = skin_points(v_posed, m.weights, T)
    if transl is not None:
        vertices = vertices + transl[:, None]
        joints = joints + transl[:, None]
        pad = torch.zeros_like(T)
        pad[..., :3, 3] = transl.expand(B, 3)[:, None]
        T = T + pad
    h36m = torch.einsum("jv,bvc->bjc", m.h36m_vertex_weights, vertices)
    if m.h36m_joint_weights is not None:
        h36m = h36m + torch.einsum("ik,bkc->bic", m.h36m_joint_weights, joints)
    return dict(vertices=vertices, joints=joints, joints_h36m=h36m,
                joints_lsp=h36m[:, list(C.H36M_TO_LSP)], transforms=T)


def _old_limb_directions(joints, rotation):
    starts, ends = [], []
    for a, b in LIMB_JOINTS:
        starts.append(joints[:, list(a)].mean(1) if isinstance(a, tuple) else joints[:, a])
        ends.append(joints[:, b])
    d = torch.stack(ends, 1) - torch.stack(starts, 1)
    if rotation is not None:
        d = torch.einsum("bij,blj->bli", rotation, d)
    return F.normalize(d, dim=-1, eps=1e-8)


def _old_labels(dirs, config):
    if config.scheme == "paper":
        bins = paper_bin_directions(config.num_bins, dirs.dtype, dirs.device)
        return (dirs @ bins.T).argmax(-1)
    p = dirs[..., 2]
    labels = torch.zeros(p.shape, dtype=torch.int64, device=p.device)
    labels[p > RELEASE_THRESHOLD] = 1
    labels[p < -RELEASE_THRESHOLD] = 2
    return labels


def _old_nbv_forward(m, betas, go, bp, transl, camera_rotation, B):
    rot = _old_rotmats(go, bp, B)
    betas = betas.expand(B, -1)
    rest_means = m.rest_means[None] + blend_shapes(betas, m.shapedirs)
    rest_joints = m.joint_template[None] + blend_shapes(betas, m.joint_shapedirs)
    joints, T = _old_forward_kinematics(rot, rest_joints, m.parents)
    if transl is not None:
        joints = joints + transl[:, None]
        T = T.clone()
        T[..., :3, 3] = T[..., :3, 3] + transl.expand(B, 3)[:, None]
    dirs = _old_limb_directions(joints, camera_rotation)
    return dict(means=skin_points(rest_means, m.skin_weights, T),
                precisions=posed_precisions(m.rest_precisions, m.skin_weights, T[..., :3, :3]),
                joints=joints, limb_directions=dirs, transforms=T,
                orientation_weights=limb_orientation_weights(dirs, m.orientation)[:, m.kernel_limb],
                orientation_labels=_old_labels(dirs, m.orientation)[:, m.kernel_limb])


# ---------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def bm():
    return load_template()


@pytest.fixture(scope="module", params=["paper", "release"])
def nbv(request, bm):
    cfg = OrientationConfig("paper") if request.param == "paper" else OrientationConfig("release", 3)
    return NeuralBodyVolume.from_body_model(bm, num_kernels=120, orientation=cfg)


def _inputs(B, seed, form):
    g = torch.Generator().manual_seed(seed)
    aa = 0.5 * torch.randn(B, 24, 3, generator=g)
    transl = torch.randn(B, 3, generator=g) + torch.tensor([0.0, 0.0, 5.0])
    betas = torch.randn(B, 10, generator=g)
    if form == "axis-angle":
        go, bp = aa[:, 0], aa[:, 1:].reshape(B, 69)
    else:
        R = axis_angle_to_matrix(aa)
        go, bp = (R[:, 0], R[:, 1:]) if form == "matrix" else (matrix_to_rot6d(R[:, 0]), matrix_to_rot6d(R[:, 1:]))
    return dict(betas=betas, global_orient=go, body_pose=bp, transl=transl)


def _to_meta(inputs):
    return {k: (v.to("meta") if isinstance(v, torch.Tensor) else v) for k, v in inputs.items()}


# ---------------------------------------------------------------------------- bit for bit


@pytest.mark.parametrize("form", ["axis-angle", "matrix", "6d"])
def test_body_model_forward_is_bitwise_the_old_code_path(bm, form):
    x = _inputs(3, 0, form)
    new = bm(**x)
    old = _old_body_forward(bm, x["betas"], x["global_orient"], x["body_pose"], x["transl"], 3)
    for key, ref in old.items():
        assert torch.equal(getattr(new, key), ref), key


@pytest.mark.parametrize("form", ["axis-angle", "matrix"])
def test_nbv_forward_is_bitwise_the_old_code_path(nbv, form):
    x = _inputs(3, 1, form)
    g = torch.Generator().manual_seed(5)
    cam_rot = axis_angle_to_matrix(0.3 * torch.randn(3, 3, generator=g))
    for rot in (None, cam_rot):
        new = nbv(**x, camera_rotation=rot)
        old = _old_nbv_forward(nbv, x["betas"], x["global_orient"], x["body_pose"], x["transl"], rot, 3)
        for key, ref in old.items():
            assert torch.equal(getattr(new, key), ref), key
    # the release scheme's three bins all occur, so its labels were compared on every branch
    if nbv.orientation.scheme == "release":
        labels = nbv(**x).orientation_labels
        assert set(labels.unique().tolist()) == {0, 1, 2}


def _cotangent_loss(outputs):
    """A fixed random linear function of every output (seeded per output)."""
    return sum((v * torch.randn(v.shape, generator=torch.Generator().manual_seed(i))).sum()
               for i, v in enumerate(outputs))


def test_body_model_gradients_are_bitwise_the_old_code_path(bm):
    x = {k: v.requires_grad_() for k, v in _inputs(3, 2, "axis-angle").items()}
    keys = ("vertices", "joints", "joints_lsp", "transforms")
    new = bm(**x)
    g_new = torch.autograd.grad(_cotangent_loss([getattr(new, k) for k in keys]), list(x.values()))
    old = _old_body_forward(bm, *x.values(), 3)
    g_old = torch.autograd.grad(_cotangent_loss([old[k] for k in keys]), list(x.values()))
    assert all(torch.equal(a, b) for a, b in zip(g_new, g_old))


def test_nbv_gradients_match_the_old_code_path(nbv):
    x = {k: v.requires_grad_() for k, v in _inputs(3, 2, "axis-angle").items()}
    keys = ("means", "precisions", "joints", "limb_directions", "orientation_weights", "transforms")
    new = nbv(**x)
    g_new = torch.autograd.grad(_cotangent_loss([getattr(new, k) for k in keys]), list(x.values()))
    old = _old_nbv_forward(nbv, *x.values(), None, 3)
    g_old = torch.autograd.grad(_cotangent_loss([old[k] for k in keys]), list(x.values()))
    # The limbs now read the joints through one unbind: each joint's cotangent is summed in
    # another order (measured: at most 4e-7 of the largest entry), so float32 rounding only.
    for a, b in zip(g_new, g_old):
        assert torch.allclose(a, b, rtol=0, atol=2e-6 * float(b.abs().max()))


def test_defaults_and_batch_broadcast_are_unchanged(bm):
    new = bm(betas=torch.zeros(1, 10), body_pose=torch.zeros(2, 69))
    old = _old_body_forward(bm, torch.zeros(1, 10), torch.zeros(2, 3), torch.zeros(2, 69), None, 2)
    assert torch.equal(new.vertices, old["vertices"]) and torch.equal(new.joints_lsp, old["joints_lsp"])


def test_new_index_buffers_stay_out_of_checkpoints(bm, nbv):
    assert "parent_idx" not in bm.state_dict() and "lsp_idx" not in bm.state_dict()
    assert "parent_idx" not in nbv.state_dict()


# ---------------------------------------------------------------------------- nothing syncs


def test_the_checker_catches_host_traffic(bm):
    meta = copy.deepcopy(bm).to("meta")
    x = _to_meta(_inputs(2, 0, "axis-angle"))
    found, _ = find_host_traffic(_old_body_forward, meta, x["betas"], x["global_orient"],
                                 x["body_pose"], x["transl"], 2)
    # the old code built the parent index with torch.as_tensor and the LSP joints with a list
    assert any("as_tensor" in f for f in found) and any("index from host" in f for f in found)
    found, _ = find_host_traffic(lambda t: t * torch.tensor(2.0), x["transl"])
    assert found and "host tensor" in found[-1]
    with pytest.raises(Exception):  # a value read on meta raises: syncs cannot go unnoticed
        find_host_traffic(lambda t: t[t > 0], x["transl"])
    # backward runs under the interposers too: a host tensor in a backward formula is found
    leaf = x["transl"].clone().requires_grad_()
    found, _ = find_host_traffic(lambda: torch.autograd.grad(_HostInBackward.apply(leaf).sum(), leaf))
    assert found and all("host tensor" in f for f in found)


class _HostInBackward(torch.autograd.Function):
    @staticmethod
    def forward(ctx, t):
        return t * 2.0

    @staticmethod
    def backward(ctx, g):
        return g * torch.ones((), dtype=g.dtype).mul(2.0)  # a CPU scalar tensor


@pytest.mark.parametrize("form", ["axis-angle", "matrix", "6d"])
def test_body_model_forward_and_backward_cause_no_host_traffic(bm, form):
    meta = copy.deepcopy(bm).to("meta")
    x = {k: v.requires_grad_() for k, v in _to_meta(_inputs(2, 0, form)).items()}

    def step():
        out = meta(**x)
        loss = out.vertices.sum() + out.joints_lsp.sum() + out.transforms.sum()
        return torch.autograd.grad(loss, list(x.values()))

    found, grads = find_host_traffic(step)
    assert found == [] and all(g.shape == v.shape for g, v in zip(grads, x.values()))
    found, _ = find_host_traffic(lambda: meta(body_pose=x["body_pose"].detach()))  # defaults
    assert found == []


def test_nbv_forward_and_backward_cause_no_host_traffic(nbv):
    meta = copy.deepcopy(nbv).to("meta")
    x = {k: v.requires_grad_() for k, v in _to_meta(_inputs(2, 0, "axis-angle")).items()}
    rot = torch.eye(3, device="meta").expand(2, 3, 3)

    def step():
        out = meta(**x, camera_rotation=rot)
        loss = (out.means.sum() + out.precisions.sum() + out.orientation_weights.sum()
                + out.orientation_labels.sum())
        return torch.autograd.grad(loss, list(x.values()))

    found, grads = find_host_traffic(step)
    assert found == [] and len(grads) == 4


def test_camera_helpers_cause_no_host_traffic():
    go = torch.eye(3, device="meta").expand(2, 3, 3)
    bp = torch.eye(3, device="meta").expand(2, 23, 3, 3)
    t = torch.zeros(2, 3, device="meta")
    K = torch.zeros(2, 3, 3, device="meta")

    def step():
        camera.flip_180(go, bp, t, t)
        camera.flip_180(go, bp, t, t, t)
        camera.translation_to_weak_perspective(camera.weak_perspective_to_translation(t))
        return camera.feature_map_intrinsics(camera.intrinsics_from_matrix(K, check=False))

    found, out = find_host_traffic(step)
    assert found == [] and out.shape == (2, 4)
    assert torch.equal(limb_orientation_labels(torch.zeros(1, 9, 3), OrientationConfig("release", 3)),
                       torch.zeros(1, 9, dtype=torch.int64))


@pytest.mark.skipif(not nbf_ext.has_extension(), reason="the renderer's meta kernels need the compiled module")
def test_a_whole_fitting_step_causes_no_host_traffic(bm):
    # the step of tests/nbv/test_nbv_graph_cuda.py (posing, render with the NBV's cutoff, loss,
    # backward) on meta, the renderer running its registered fake kernels
    meta = NeuralBodyVolume.from_body_model(bm, num_kernels=60).to("meta")
    x = {k: v.requires_grad_() for k, v in _to_meta(_inputs(2, 0, "axis-angle")).items()}
    features = torch.zeros(meta.num_kernels, 16, device="meta")
    target = torch.zeros(2, 80, 80, 16, device="meta")
    intrinsics = camera.feature_map_intrinsics(camera.crop_intrinsics(2, device="meta"))

    def step():
        out = meta(**x)
        r = meta.render(out, features, intrinsics, (80, 80), 10)
        loss = 1.0 - (r.features * target).sum(-1).mean() + 0.1 * r.weights.sum(-1).mean()
        return torch.autograd.grad(loss, list(x.values()))

    found, grads = find_host_traffic(step)
    assert found == [] and [g.shape for g in grads] == [v.shape for v in x.values()]
