"""The CPU kernels against the pure-PyTorch reference and the contract (docs/renderer.md)."""

import math
import os
import subprocess
import sys

import pytest
import torch

import nbf_ext
from scenes import FAMILIES, Scene, make_scene

pytestmark = pytest.mark.skipif(not nbf_ext.has_extension(), reason="compiled extension not built")

# Tolerances, relative to the largest magnitude of the reference output.
# float64: both sides evaluate the same closed form in a different operation order: ~1e-13.
# float32: the kernels' float32 arithmetic against the float64 reference. Measured: <= 2e-6 on
#   the near-camera families, 1.3e-5 on the body family, where r = mu - l d cancels 35 m down
#   to a few cm before q = 4000 |r|^2 is formed. 1e-4 leaves a margin of ~8x.
RTOL = {torch.float64: 1e-10, torch.float32: 1e-4}


def close(a, b, dtype, scale=None):
    scale = float(b.abs().max()) if scale is None else scale
    err = float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
    return err <= RTOL[dtype] * max(scale, 1e-12), f"max abs err {err:.3e} vs scale {scale:.3e}"


def cotangents(out, seed=1):
    gen = torch.Generator().manual_seed(seed)
    # Drawn in float64 whatever the output dtype, so float32 and float64 runs share them.
    return (
        torch.randn(out.features.shape, generator=gen, dtype=torch.float64),
        torch.randn(out.weights.shape, generator=gen, dtype=torch.float64),
    )


def render_with_grads(fn, scene, k, grads=("means", "precisions", "features"), **kw):
    m, p, f = (t.detach().clone().requires_grad_(name in grads) for t, name in zip(scene.args()[:3], ("means", "precisions", "features")))
    out = fn(m, p, f, scene.intrinsics, scene.image_size, k, **kw)
    cf, cw = cotangents(out)
    loss = (out.features * cf.to(out.features.dtype)).sum() + (out.weights * cw.to(out.weights.dtype)).sum()
    loss.backward()
    return out, [t.grad for t in (m, p, f)]


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("shared", [True, False])
def test_forward_float64_matches_reference(family, shared):
    scene = make_scene(family, shared=shared, seed=3)
    out = nbf_ext.render(*scene.args(), max_kernels_per_pixel=6)
    ref = nbf_ext.render_reference(*scene.args(), max_kernels_per_pixel=6)
    assert torch.equal(out.indices, ref.indices)
    assert (out.indices[..., 0] >= 0).any(), "scene renders nothing: the test would prove nothing"
    for a, b in ((out.features, ref.features), (out.weights, ref.weights)):
        ok, msg = close(a, b, torch.float64)
        assert ok, msg


@pytest.mark.parametrize("family", FAMILIES)
def test_forward_float32_matches_float64_reference(family):
    scene = make_scene(family, seed=5)
    ref = nbf_ext.render_reference(*scene.args(), max_kernels_per_pixel=6)
    out = nbf_ext.render(*scene.to(dtype=torch.float32).args(), max_kernels_per_pixel=6)
    # Selections may differ only at float32 near-ties of depth or at the cutoff, where the
    # weight is ~e^-23; demand near-total agreement and compare values where they agree.
    same = (out.indices == ref.indices).all(-1)
    assert same.float().mean() > 0.995
    ok, msg = close(out.weights[same], ref.weights[same], torch.float32, float(ref.weights.abs().max()))
    assert ok, msg
    ok, msg = close(out.features[same], ref.features[same], torch.float32, float(ref.features.abs().max()))
    assert ok, msg


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("shared", [True, False])
def test_gradients_float64_match_reference(family, shared):
    scene = make_scene(family, shared=shared, seed=7)
    _, got = render_with_grads(nbf_ext.render, scene, 5)
    _, want = render_with_grads(nbf_ext.render_reference, scene, 5)
    for name, g, r in zip(("means", "precisions", "features"), got, want):
        # NaN inputs (degenerate family) are never selected, so every gradient is finite.
        assert torch.isfinite(g).all(), name
        ok, msg = close(g, r, torch.float64, float(r.abs().max()) + 1e-30)
        assert ok, f"{name}: {msg}"
    assert torch.equal(got[1], got[1].transpose(-1, -2)), "precision gradient must be symmetric"


@pytest.mark.parametrize("family", FAMILIES)
def test_gradients_float32_match_float64_reference(family):
    scene = make_scene(family, seed=11)
    _, want = render_with_grads(nbf_ext.render_reference, scene, 5)
    _, got = render_with_grads(nbf_ext.render, scene.to(dtype=torch.float32), 5)
    for name, g, r in zip(("means", "precisions", "features"), got, want):
        rel = float((g.double() - r).norm() / r.norm())
        # Relative to the whole gradient's norm. Measured: <= 5.4e-6 on the near-camera
        # families, 1.7e-4 on the body family (its float32 cancellation, see RTOL, is
        # amplified by A = 4000 in the gradients). A wrong formula is off by O(1).
        assert rel < (1e-3 if family == "body" else 5e-5), f"{name}: relative error {rel:.2e}"


def separated_scene(seed, n=4, d=3):
    """Kernels at well-separated depths near the optical axis: finite differences change
    neither the selection nor the slot order, so gradcheck sees a smooth function."""
    gen = torch.Generator().manual_seed(seed)
    z = torch.arange(n, dtype=torch.float64) * 0.7 + 2.0
    xy = (torch.rand(n, 2, generator=gen, dtype=torch.float64) - 0.5) * 0.2
    means = torch.cat([xy * z[:, None], z[:, None]], -1)[None]
    from scenes import anisotropic_precisions

    prec = anisotropic_precisions(1, n, gen, torch.float64, 0.15, 0.4)
    feats = torch.randn(n, d, generator=gen, dtype=torch.float64)
    intr = torch.tensor([[6.0, 6.5, 3.1, 2.6]], dtype=torch.float64)
    return means, prec, feats, intr


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_gradcheck_float64(seed):
    means, prec, feats, intr = separated_scene(seed)

    def fn(m, p, f):
        out = nbf_ext.render(m, p, f, intr, (5, 6), 4, cutoff=200.0)
        return out.features, out.weights

    inputs = tuple(t.clone().requires_grad_() for t in (means, prec, feats))
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def adversarial_scene(seed, dtype=torch.float64):
    """Kernels on tile borders, huge and tiny, needle-like, behind or around the camera."""
    base = make_scene("anisotropic", b=2, n=48, h=33, w=35, seed=seed, dtype=dtype)
    m, p = base.means.clone(), base.precisions.clone()
    fx, fy, cx, cy = base.intrinsics[0]
    # Centres projecting exactly onto tile borders (multiples of 16 +- 0.5 px).
    for i, (u, v) in enumerate([(15.5, 15.5), (16.0, 16.0), (31.5, 0.0), (0.0, 31.5), (16.5, 32.0)]):
        z = 3.0
        m[:, i] = torch.tensor([(u - cx) / fx * z, (v - cy) / fy * z, z], dtype=dtype)
    p[:, 5] = torch.eye(3, dtype=dtype) * 1e-3  # a huge kernel covering everything
    p[:, 6] = torch.eye(3, dtype=dtype) * 1e5  # a tiny one
    p[:, 7] = torch.diag(torch.tensor([1e4, 1e-2, 1e4], dtype=dtype))  # a needle along y
    m[:, 8] = torch.tensor([0.0, 0.0, 0.05], dtype=dtype)  # around the camera
    m[:, 9] = torch.tensor([0.1, 0.0, -1.0], dtype=dtype)  # behind it
    p[:, 9] = torch.eye(3, dtype=dtype) * 0.5
    m[:, 10] = torch.tensor([5.0, 0.0, 1.0], dtype=dtype)  # off-screen but large enough to reach in
    p[:, 10] = torch.eye(3, dtype=dtype) * 0.05
    return Scene(m, p, base.features, base.intrinsics, base.image_size)


def _frustum_scene(n, size, seed, dtype):
    """Kernels spread in depth 2..10 m in a frustum (the W-scale family, small)."""
    gen = torch.Generator().manual_seed(seed)
    z = 2 + 8 * torch.rand(1, n, 1, generator=gen, dtype=torch.float64)
    xy = (torch.rand(1, n, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 0.5 * z
    sig = 0.01 + 0.05 * torch.rand(1, n, 1, 1, generator=gen, dtype=torch.float64)
    prec = torch.eye(3, dtype=torch.float64).expand(1, n, 3, 3) / (2 * sig**2)
    intr = torch.tensor([[size, size, size / 2, size / 2]], dtype=torch.float64)
    feats = torch.randn(n, 8, generator=gen, dtype=torch.float64)
    return Scene(torch.cat([xy, z], -1), prec, feats, intr, (size, size)).to(dtype=dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_depth_order_changes_nothing(dtype):
    # Binned tile lists are sorted by a depth lower bound, so a pixel skips kernels that cannot
    # enter its first K slots and a tile stops early; binning=False is the plain traversal of
    # every kernel in index order. The selection is by (l, index), a total order, so every
    # output must be bitwise equal. The frustum scene has many kernels per pixel (early stops
    # happen), the adversarial one kernels around and behind the camera and needles (bounds near
    # or below zero), near < 0 turns the order off.
    scenes = [_frustum_scene(3000, 64, 0, dtype), adversarial_scene(0, dtype),
              make_scene("anisotropic", seed=3, dtype=dtype), make_scene("body", b=1, n=858, h=80, w=80, seed=1, dtype=dtype)]
    for scene in scenes:
        for kw in (dict(max_kernels_per_pixel=1), dict(max_kernels_per_pixel=10), dict(max_kernels_per_pixel=4, cutoff=2.0),
                   dict(max_kernels_per_pixel=4, near=-1.0)):
            ordered = nbf_ext.render(*scene.args(), **kw)
            plain = nbf_ext.render(*scene.args(), binning=False, **kw)
            assert all(torch.equal(x, y) for x, y in zip(ordered, plain)), kw
    # The frustum scene does fill the slots (so the bound can stop pixels): most pixels hold K = 10.
    full = nbf_ext.render(*scenes[0].args(), max_kernels_per_pixel=10).indices[..., -1] >= 0
    assert full.float().mean() > 0.5


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("near", [0.0, -2.0])
@pytest.mark.parametrize("cutoff", [nbf_ext.DEFAULT_CUTOFF, 2.0])
def test_binning_never_changes_the_result(seed, near, cutoff):
    scene = adversarial_scene(seed)
    kw = dict(max_kernels_per_pixel=7, cutoff=cutoff, near=near)
    brute = nbf_ext.render(*scene.args(), binning=False, **kw)
    for tile in (1, 5, 16, 64):
        out = nbf_ext.render(*scene.args(), tile_size=tile, **kw)
        assert torch.equal(out.indices, brute.indices), f"tile {tile}"
        assert torch.equal(out.weights, brute.weights) and torch.equal(out.features, brute.features)
    ref = nbf_ext.render_reference(*scene.args(), **kw)
    assert torch.equal(brute.indices, ref.indices)


def test_results_independent_of_thread_count():
    scene = make_scene("overlapping", b=3, n=200, h=40, w=37, seed=2, dtype=torch.float32)
    results = []
    old = torch.get_num_threads()
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            out, grads = render_with_grads(nbf_ext.render, scene, 8)
            results.append((out, grads))
    finally:
        torch.set_num_threads(old)
    (o0, g0) = results[0]
    for o, g in results[1:]:
        assert all(torch.equal(a, b) for a, b in zip(o, o0))
        assert all(torch.equal(a, b) for a, b in zip(g, g0))


@pytest.mark.parametrize("shared", [True, False])
def test_splat_is_the_adjoint_of_render_in_features(shared):
    scene = make_scene("overlapping", shared=shared, seed=4)
    out = nbf_ext.render(*scene.args(), max_kernels_per_pixel=5)
    g = torch.randn(out.features.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    sums, wsum = nbf_ext.splat(out.indices, out.weights, g, scene.means.shape[1])
    lhs = (out.features * g).sum()
    rhs = (scene.features * (sums.sum(0) if shared else sums)).sum()
    assert math.isclose(float(lhs), float(rhs), rel_tol=1e-11)
    ref_sums, ref_wsum = nbf_ext.splat_reference(out.indices, out.weights, g, scene.means.shape[1])
    assert torch.allclose(sums, ref_sums, rtol=1e-12, atol=1e-12)
    assert torch.allclose(wsum, ref_wsum, rtol=1e-12, atol=1e-12)
    visible = torch.zeros_like(wsum, dtype=torch.bool)
    for b in range(wsum.shape[0]):
        visible[b, out.indices[b][out.indices[b] >= 0].long()] = True
    assert torch.equal(wsum > 0, visible)


def test_splat_gradcheck():
    scene = make_scene("overlapping", b=1, n=6, h=5, w=6, seed=1)
    out = nbf_ext.render(*scene.args(), max_kernels_per_pixel=3)
    img = torch.randn(1, 5, 6, 4, dtype=torch.float64, requires_grad=True)
    w = out.weights.clone().requires_grad_()

    def fn(w_, img_):
        s, ws = nbf_ext.splat(out.indices, w_, img_, 6)
        return s, ws

    assert torch.autograd.gradcheck(fn, (w, img))


def test_gradient_subsets_are_each_correct():
    scene = make_scene("anisotropic", seed=9)
    _, full = render_with_grads(nbf_ext.render, scene, 4)
    for subset in (("means",), ("precisions",), ("features",), ("precisions", "features")):
        _, part = render_with_grads(nbf_ext.render, scene, 4, grads=subset)
        for name, g_full, g in zip(("means", "precisions", "features"), full, part):
            if name in subset:
                assert torch.allclose(g, g_full, rtol=0, atol=1e-12), name
            else:
                assert g is None


def test_empty_scene_and_no_kernels():
    scene = make_scene("anisotropic", n=0)
    means = scene.means.requires_grad_()
    out = nbf_ext.render(means, scene.precisions, scene.features, scene.intrinsics, (4, 5), 3)
    assert out.features.shape == (2, 4, 5, 8) and out.weights.shape == (2, 4, 5, 3)
    assert (out.indices == -1).all() and (out.features == 0).all() and (out.weights == 0).all()
    out.features.sum().backward()
    assert means.grad.shape == (2, 0, 3)
    far = make_scene("anisotropic", seed=1)
    far.means[..., 2] = -far.means[..., 2]  # everything behind the camera
    out = nbf_ext.render(*far.args(), 3)
    assert (out.indices == -1).all()


def test_degenerate_kernels_never_selected_and_nan_features_propagate():
    scene = make_scene("degenerate", seed=0)
    scene.features[7] = math.nan
    out = nbf_ext.render(*scene.args(), max_kernels_per_pixel=8)
    for bad in range(5):
        assert not (out.indices == bad).any(), f"degenerate kernel {bad} was selected"
    hits7 = (out.indices == 7).any(-1)
    assert hits7.any(), "kernel 7 must be visible for this test to mean anything"
    assert torch.isnan(out.features[hits7]).all(-1).all()
    assert torch.isfinite(out.features[~hits7]).all()


def test_non_contiguous_inputs():
    scene = make_scene("anisotropic", seed=2)
    m = scene.means.transpose(0, 1).contiguous().transpose(0, 1)
    p = scene.precisions.transpose(-1, -2).contiguous().transpose(-1, -2)
    f = scene.features.t().contiguous().t()
    intr = torch.cat([scene.intrinsics, scene.intrinsics], 1)[:, ::2]
    assert not (m.is_contiguous() or p.is_contiguous() or f.is_contiguous() or intr.is_contiguous())
    a = nbf_ext.render(m, p, f, scene.intrinsics, scene.image_size, 4)
    b = nbf_ext.render(*scene.args(), 4)
    assert all(torch.equal(x, y) for x, y in zip(a, b))


BAD = [
    (dict(means=torch.zeros(2, 5, 2)), "means must have shape"),
    (dict(means=torch.zeros(2, 5, 3, dtype=torch.int64)), "means must have dtype"),
    (dict(means=torch.zeros(2, 5, 3, dtype=torch.float16)), "means must have dtype"),
    (dict(precisions=torch.zeros(2, 4, 3, 3)), "precisions must have shape"),
    (dict(features=torch.zeros(4, 8)), "features must have shape"),
    (dict(features=torch.zeros(3, 5, 8)), "features must have shape"),
    (dict(features=torch.zeros(2, 5, 8, 1)), "features must have shape"),
    (dict(intrinsics=torch.zeros(2, 3)), "intrinsics must have shape"),
    (dict(features=torch.zeros(5, 8, dtype=torch.float32)), "dtype of means"),
    (dict(image_size=(0, 4)), "image_size must be positive"),
    (dict(image_size=(4,)), "image_size must be a pair"),
    (dict(max_kernels_per_pixel=0), "max_kernels_per_pixel"),
    (dict(max_kernels_per_pixel=33), "max_kernels_per_pixel"),
    (dict(cutoff=0.0), "cutoff"),
    (dict(cutoff=math.nan), "cutoff"),
    (dict(means="nope"), "means must be a torch.Tensor"),
    # Mixed devices; the meta device stands in for a second device on a machine without a GPU.
    (dict(intrinsics=torch.ones(2, 4, dtype=torch.float64, device="meta")), "must be on one device"),
]


@pytest.mark.parametrize("change,match", BAD)
def test_bad_inputs_raise_value_error(change, match):
    kw = dict(
        means=torch.zeros(2, 5, 3, dtype=torch.float64),
        precisions=torch.eye(3, dtype=torch.float64).expand(2, 5, 3, 3),
        features=torch.zeros(5, 8, dtype=torch.float64),
        intrinsics=torch.ones(2, 4, dtype=torch.float64),
        image_size=(4, 4),
    )
    kw.update(change)
    with pytest.raises(ValueError, match=match):
        nbf_ext.render(**kw)
    with pytest.raises(ValueError, match=match):
        nbf_ext.render_reference(**kw)


def test_direct_op_calls_are_checked_too():
    with pytest.raises(ValueError, match="max_kernels_per_pixel"):
        torch.ops.nbf.render_forward(torch.zeros(1, 2, 3), torch.zeros(1, 2, 3, 3), torch.zeros(2, 4),
                                     torch.ones(1, 4), 4, 4, 40, 23.0, 0.0, 1.0, 16, True)
    idx = torch.full((1, 2, 2, 1), 5, dtype=torch.int32)
    with pytest.raises(ValueError, match="num_kernels"):
        torch.ops.nbf.splat_forward(idx, torch.ones(1, 2, 2, 1), torch.ones(1, 2, 2, 3), 3)
    with pytest.raises(ValueError, match="kernel index >= N"):
        torch.ops.nbf.render_backward(torch.zeros(1, 3, 3), torch.eye(3).expand(1, 3, 3, 3).contiguous(),
                                      torch.zeros(3, 2), torch.ones(1, 4), idx, torch.ones(1, 2, 2, 1), None,
                                      torch.ones(1, 2, 2, 1),
                                      1.0, False, True, True, False)


def test_bad_splat_inputs():
    idx = torch.zeros(1, 3, 3, 2, dtype=torch.int32)
    w = torch.ones(1, 3, 3, 2)
    with pytest.raises(ValueError, match="weights must have shape"):
        nbf_ext.splat(idx, torch.ones(1, 3, 3, 3), torch.ones(1, 3, 3, 4), 2)
    with pytest.raises(ValueError, match="image_features must have shape"):
        nbf_ext.splat(idx, w, torch.ones(1, 3, 4, 4), 2)
    with pytest.raises(ValueError, match="indices must have dtype"):
        nbf_ext.splat(idx.float(), w, torch.ones(1, 3, 3, 4), 2)


def test_import_without_compiled_module_falls_back_with_a_warning(tmp_path):
    code = (
        "import warnings, torch\n"
        "warnings.simplefilter('always')\n"
        "import nbf_ext\n"
        "assert not nbf_ext.has_extension()\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    out = nbf_ext.render(torch.tensor([[[0., 0., 3.]]]), 10 * torch.eye(3)[None, None], torch.ones(1, 2),\n"
        "                         torch.tensor([[4., 4., 2., 2.]]), (5, 5), 2)\n"
        "assert any('pure-PyTorch reference' in str(x.message) for x in w), [str(x.message) for x in w]\n"
        "assert out.indices[0, 2, 2, 0] == 0\n"
        "print('fallback ok')\n"
    )
    env = dict(os.environ, NBF_EXT_LIBRARY=str(tmp_path / "missing.so"))
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "fallback ok" in res.stdout


def test_direct_backward_rejects_more_than_32_slots():
    idx = torch.arange(40, dtype=torch.int32).expand(1, 4, 4, 40).contiguous()
    with pytest.raises(ValueError, match="K in 1..32"):
        torch.ops.nbf.render_backward(torch.zeros(1, 50, 3), torch.eye(3).expand(1, 50, 3, 3).contiguous(),
                                      torch.zeros(50, 2), torch.ones(1, 4), idx, torch.ones(1, 4, 4, 40), None,
                                      torch.ones(1, 4, 4, 40),
                                      1.0, False, True, True, True)


def test_validity_is_decided_in_float64_for_ill_conditioned_float32_precisions():
    # Indefinite matrices with eigenvalues spanning 8 decades: float32 minors can round
    # positive. The true float64 eigenvalues of the float32 entries decide, in every backend.
    from nbf_ext._reference import symmetrize, valid_kernels
    from scenes import random_rotations

    gen = torch.Generator().manual_seed(0)
    n = 4000
    r = random_rotations((1, n), gen, torch.float64)
    eig = torch.tensor([1e4, 1e-4, -1e-4], dtype=torch.float64)
    eig = eig[torch.stack([torch.randperm(3, generator=gen) for _ in range(n)])]
    prec = (r @ torch.diag_embed(eig[None]) @ r.transpose(-1, -2)).float()
    truth = (torch.linalg.eigvalsh(symmetrize(prec).double()) > 0).all(-1)
    means = torch.tensor([0.0, 0.0, 2.0]).expand(1, n, 3).contiguous()
    assert torch.equal(valid_kernels(means, symmetrize(prec)), truth)
    # Rendered: an invalid kernel is never selected, and the extension agrees with the reference.
    scene = Scene(means + torch.randn(1, n, 3, generator=gen) * 0.2, prec, torch.randn(n, 2, generator=gen),
                  torch.tensor([[8.0, 8.0, 4.0, 4.0]]), (9, 9))
    out = nbf_ext.render(*scene.args(), 4, cutoff=50.0)
    ref = nbf_ext.render_reference(*scene.args(), 4, cutoff=50.0)
    assert torch.equal(out.indices, ref.indices)
    selected = out.indices[out.indices >= 0].unique().long()
    assert truth[0, selected].all()


def test_second_order_gradients_raise_instead_of_returning_nothing():
    scene = make_scene("anisotropic", seed=3)
    m = scene.means.clone().requires_grad_()
    out = nbf_ext.render(m, scene.precisions, scene.features, scene.intrinsics, scene.image_size, 4)
    (g,) = torch.autograd.grad(out.features.square().sum(), m, create_graph=True)
    with pytest.raises(RuntimeError):
        g.sum().backward()
