"""One fitting step in one CUDA graph: NBV forward + render + a scalar loss + backward to
β, pose and translation, captured once and replayed with new inputs, against eager runs of the
same inputs. Skipped without a CUDA device (CI has none); run on the GPU machine."""

import math

import pytest
import torch
import torch.nn.functional as F

import nbf_ext
from nbf import camera
from nbf.body import load_template
from nbf.nbv import NeuralBodyVolume

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not (torch.cuda.is_available() and nbf_ext.has_cuda_kernels()),
                       reason="needs CUDA and the CUDA kernels"),
]

B, D, SIZE, K = 4, 16, 80, 10  # batch, feature dimension, feature map (80 × 80), slots


@pytest.fixture(scope="module")
def scene():
    nbv = NeuralBodyVolume.from_body_model(load_template()).cuda()
    g = torch.Generator().manual_seed(0)
    features = F.normalize(torch.randn(nbv.num_kernels, D, generator=g), dim=1).cuda()
    target = F.normalize(torch.randn(B, SIZE, SIZE, D, generator=g), dim=-1).cuda()
    intrinsics = camera.feature_map_intrinsics(camera.crop_intrinsics(B, device="cuda"))
    return nbv, features, target, intrinsics


def _inputs(seed):
    """(betas, global_orient, body_pose, transl): an upright body facing the camera, ~55 px
    tall in the 80-px map (weak perspective s ≈ 0.8 on the 320-px crop)."""
    g = torch.Generator().manual_seed(seed)
    go = torch.tensor([math.pi, 0.0, 0.0]) + 0.2 * torch.randn(B, 3, generator=g)
    wp = torch.tensor([0.8, 0.0, 0.1]) + 0.05 * torch.randn(B, 3, generator=g)
    return [t.cuda() for t in (0.5 * torch.randn(B, 10, generator=g), go,
                               0.3 * torch.randn(B, 69, generator=g),
                               camera.weak_perspective_to_translation(wp))]


def _step(scene, leaves):
    nbv, features, target, intrinsics = scene
    betas, go, bp, transl = leaves
    out = nbv(betas=betas, global_orient=go, body_pose=bp, transl=transl)
    r = nbv.render(out, features, intrinsics, (SIZE, SIZE), K)
    # both outputs carry gradient: feature agreement plus a silhouette-like weight term
    loss = 1.0 - (r.features * target).sum(-1).mean() + 0.1 * r.weights.sum(-1).mean()
    return loss.detach(), torch.autograd.grad(loss, leaves)


def _capture(scene, static):
    """The step captured as the PyTorch docs prescribe: warm-up on a side stream, then one
    capture; returns the graph and its static outputs."""
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):
            _step(scene, static)
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        loss, grads = _step(scene, static)
    return graph, loss, grads


def _replay_against_eager(scene, seeds):
    """Capture at inputs of seeds[0], replay at each later seed; yields (graph, eager) results."""
    static = [t.clone().requires_grad_() for t in _inputs(seeds[0])]
    graph, loss, grads = _capture(scene, static)
    for seed in seeds[1:]:
        new = _inputs(seed)
        with torch.no_grad():
            for s, n in zip(static, new):
                s.copy_(n)
        graph.replay()
        torch.cuda.synchronize()
        replayed = (loss.clone(), [g.clone() for g in grads])
        eager = _step(scene, [n.clone().requires_grad_() for n in new])
        yield replayed, eager


def _check_nontrivial(loss, grads):
    assert torch.isfinite(loss) and all(torch.isfinite(g).all() for g in grads)
    assert all(g.abs().max() > 0 for g in grads), "the body left the view: nothing was tested"


def test_graph_replay_is_bitwise_eager_in_deterministic_mode(scene, monkeypatch):
    # cuBLAS refuses deterministic mode unless its workspace is pinned
    monkeypatch.setenv("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        results = list(_replay_against_eager(scene, (0, 1, 2)))
    finally:
        torch.use_deterministic_algorithms(False)
    for (g_loss, g_grads), (e_loss, e_grads) in results:
        _check_nontrivial(e_loss, e_grads)
        # same kernels, same order, no atomics (the renderer's deterministic backward, the
        # index backward's sorted accumulation): the same bits
        assert torch.equal(g_loss, e_loss)
        for name, a, b in zip(("betas", "global_orient", "body_pose", "transl"), g_grads, e_grads):
            assert torch.equal(a, b), f"{name}: max abs diff {float((a - b).abs().max()):.3e}"
    assert not torch.equal(results[0][0][0], results[1][0][0])  # replays read their new inputs


def test_graph_replay_matches_eager(scene):
    for (g_loss, g_grads), (e_loss, e_grads) in _replay_against_eager(scene, (0, 3, 4)):
        _check_nontrivial(e_loss, e_grads)
        assert torch.equal(g_loss, e_loss)  # the forward has no atomics
        # The renderer's default backward accumulates float32 atomics in arbitrary order: each
        # kernel's gradient sums a few hundred slot terms, so reordering moves it by ~1e-7 of
        # its size; summed over the kernels into pose, ~1e-6 of the largest entry. 1e-5 of the
        # largest entry (per tensor) leaves a margin of ten.
        for name, a, b in zip(("betas", "global_orient", "body_pose", "transl"), g_grads, e_grads):
            scale = float(b.abs().max())
            assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * scale), \
                f"{name}: max abs diff {float((a - b).abs().max()):.3e} of {scale:.3e}"


def test_eager_step_does_not_synchronize(scene):
    leaves = [t.requires_grad_() for t in _inputs(5)]
    bm = load_template().cuda()
    _step(scene, leaves)  # first calls (cuBLAS handles, allocator) outside the check
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        with pytest.raises(RuntimeError):  # the mode is on: a value read raises
            leaves[0].sum().item()
        loss, grads = _step(scene, leaves)  # posing, render and backward: no sync anywhere
        out = bm(body_pose=leaves[2].detach())
    finally:
        torch.cuda.set_sync_debug_mode("default")
    _check_nontrivial(loss, grads)
    assert out.joints_lsp.shape == (B, 14, 3)
