"""The CUDA kernels against the CPU kernels, the reference and the contract. Skipped without a
CUDA device (CI has none); run on the GPU machine, see experiments/device_run.sh."""


import pytest
import torch

import nbf_ext
from scenes import FAMILIES, Scene, make_scene
from test_render_cpu import adversarial_scene, cotangents

pytestmark = pytest.mark.skipif(
    not (torch.cuda.is_available() and nbf_ext.has_cuda_kernels()), reason="needs CUDA and the CUDA kernels"
)

# float32 on both devices; the GPU contracts a*b+c into FMAs where the CPU build may not, so
# values differ by a few ulp of the O(1) weights. 1e-4 relative is the CPU float32 table's value.
RTOL32 = 1e-4


def render_grads(scene, k, device, grads=("means", "precisions", "features"), **kw):
    sc = scene.to(device=device, dtype=torch.float32)
    ts = [t.clone().requires_grad_(nm in grads) for t, nm in zip(sc.args()[:3], ("means", "precisions", "features"))]
    out = nbf_ext.render(*ts, sc.intrinsics, sc.image_size, k, **kw)
    cf, cw = cotangents(out)
    loss = (out.features * cf.to(device, torch.float32)).sum() + (out.weights * cw.to(device, torch.float32)).sum()
    loss.backward()
    return [o.cpu() for o in out], [t.grad.cpu() if t.grad is not None else None for t in ts]


def assert_parity(a_out, b_out, a_grads=None, b_grads=None, agree=0.999):
    same = (a_out[2] == b_out[2]).all(-1)
    assert same.float().mean() >= agree, f"slot selections agree on {same.float().mean():.5f} of pixels"
    for x, y in zip(a_out[:2], b_out[:2]):
        x, y = x.detach(), y.detach()
        scale = float(y.abs().max()) + 1e-30 if y.numel() else 1.0
        err = float((x[same] - y[same]).abs().max()) if same.any() else 0.0
        assert err <= RTOL32 * scale, f"max abs err {err:.3e} vs scale {scale:.3e}"
    if a_grads is not None and same.all():
        for name, g, r in zip(("means", "precisions", "features"), a_grads, b_grads):
            if r is None:
                assert g is None
                continue
            rel = float((g - r).norm() / (r.norm() + 1e-30))
            # Whole-gradient relative error; float32 sums over thousands of pixels in a
            # different order (atomics) on the GPU. Measured on the CPU side at <= 2e-4.
            assert rel < 1e-3, f"{name}: {rel:.2e}"


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("k", [1, 5, 10, 16, 32])
def test_cuda_matches_cpu(family, shared, k):
    # K <= 10 takes the backward's register form, K > 10 its column form; 37 x 45 pixels leave
    # partial tiles and warp blocks at the borders.
    scene = make_scene(family, b=3, n=120, d=9 if k == 5 else 16, h=37, w=45, seed=k, shared=shared)
    cpu = render_grads(scene, k, "cpu")
    gpu = render_grads(scene, k, "cuda")
    assert_parity(gpu[0], cpu[0], gpu[1], cpu[1])


@pytest.mark.parametrize("d", [64, 128])
def test_cuda_wide_feature_paths(d):
    # The W-fit feature sizes: the forward's gather and the backward's dot products take two or
    # four float4 a lane (gather_rows / pixel_dots_rows) at 8 lanes a pixel. Against the CPU
    # (whole-gradient check where all slots agree), in both backward modes.
    scene = make_scene("body", b=2, n=858, d=d, h=80, w=80, seed=7)
    cpu = render_grads(scene, 10, "cpu")
    gpu = render_grads(scene, 10, "cuda")
    assert_parity(gpu[0], cpu[0], gpu[1], cpu[1])
    det = _grads_of(scene, 10, ("means", "precisions", "features"), deterministic=True)
    for g, h in zip(det, gpu[1]):
        assert torch.allclose(g, h, rtol=1e-4, atol=1e-5 * float(h.abs().max()))


@pytest.mark.parametrize("family", ["anisotropic", "body", "degenerate"])
def test_cuda_matches_float64_reference(family):
    scene = make_scene(family, seed=2)
    ref = nbf_ext.render_reference(*scene.args(), 6)
    out = nbf_ext.render(*scene.to(device="cuda", dtype=torch.float32).args(), 6)
    assert_parity([o.cpu() for o in out], list(ref))


def big_scene(n=100_000, b=2, size=256, seed=0):
    """N = 1e5 kernels spread in a frustum (the W-scale workload's family)."""
    gen = torch.Generator().manual_seed(seed)
    z = 2 + 8 * torch.rand(b, n, 1, generator=gen)
    xy = (torch.rand(b, n, 2, generator=gen) * 2 - 1) * 0.5 * z
    from scenes import anisotropic_precisions

    prec = anisotropic_precisions(b, n, gen, torch.float32, 0.005, 0.03)
    feats = torch.randn(n, 32, generator=gen)
    intr = torch.tensor([[size, size, size / 2, size / 2]], dtype=torch.float32).repeat(b, 1)
    return Scene(torch.cat([xy, z], -1), prec, feats, intr, (size, size))


def test_cuda_matches_cpu_on_1e5_kernels():
    scene = big_scene()
    cpu = render_grads(scene, 16, "cpu", grads=("means",))
    gpu = render_grads(scene, 16, "cuda", grads=("means",))
    assert (cpu[0][2][..., 0] >= 0).float().mean() > 0.5
    assert_parity(gpu[0], cpu[0], agree=0.999)
    same = (gpu[0][2] == cpu[0][2]).all(-1).all()
    if same:
        rel = float((gpu[1][0] - cpu[1][0]).norm() / cpu[1][0].norm())
        assert rel < 1e-3


@pytest.mark.parametrize("mode", ["auto", "lists", "scan"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cuda_binning_equals_brute_force(seed, mode, monkeypatch):
    # auto: small scenes have each tile scan all rectangles, large ones build per-tile lists;
    # both ways, forced, must select exactly what the unbinned scan selects.
    monkeypatch.setenv("NBF_CUDA_BINNING", mode)
    scene = adversarial_scene(seed).to(device="cuda", dtype=torch.float32)
    for kw in (dict(), dict(near=-2.0), dict(cutoff=2.0)):
        a = nbf_ext.render(*scene.args(), 7, **kw)
        b = nbf_ext.render(*scene.args(), 7, binning=False, **kw)
        assert all(torch.equal(x, y) for x, y in zip(a, b))


def dense_scene(b=2, n=6000, size=128, seed=0):
    """The W-dense family, small: isotropic kernels of 2.5 px at z ~ U(3, 6) m filling the view,
    so that each spans about 3 x 3 tiles (the lists need ~8 entries a kernel here, ~100k in
    all) and a pixel has ~300 candidates, as at W-dense's 512 x 512 with 1e5 kernels."""
    gen = torch.Generator().manual_seed(seed)
    f = 600.0 * size / 512
    z = 3 + 3 * torch.rand(b, n, 1, generator=gen)
    xy = (torch.rand(b, n, 2, generator=gen) - 0.5) * (size / f) * z
    sigma = 2.5 * z[..., None] / f
    prec = torch.eye(3).expand(b, n, 3, 3) / (2 * sigma**2)
    feats = torch.randn(n, 8, generator=gen)
    intr = torch.tensor([[f, f, size / 2, size / 2]]).repeat(b, 1)
    return Scene(torch.cat([xy, z], -1), prec, feats, intr, (size, size))


@pytest.mark.parametrize("capacity", ["1000", "40000"])
def test_cuda_list_overflow_falls_back_per_tile_not_truncates(capacity, monkeypatch):
    # Tiles whose list segment does not fit the capacity scan all kernels instead; the others
    # keep their lists. 1000 entries: every tile but the first few scans; 40k of the ~100k
    # needed: a prefix of the tiles keeps lists. Either way the result is the full lists' bitwise,
    # and the CPU backend's (forward and gradients).
    scene = dense_scene()
    sc = scene.to(device="cuda")
    full = nbf_ext.render(*sc.args(), 16)
    monkeypatch.setenv("NBF_CUDA_LIST_CAPACITY", capacity)
    small = nbf_ext.render(*sc.args(), 16)
    assert all(torch.equal(x, y) for x, y in zip(full, small))
    gpu = render_grads(scene, 16, "cuda", grads=("means",))
    monkeypatch.delenv("NBF_CUDA_LIST_CAPACITY")
    cpu = render_grads(scene, 16, "cpu", grads=("means",))
    assert (cpu[0][2][..., -1] >= 0).float().mean() > 0.5  # slots full: dense enough to matter
    assert_parity(gpu[0], cpu[0], agree=0.999)
    if (gpu[0][2] == cpu[0][2]).all():
        assert float((gpu[1][0] - cpu[1][0]).norm() / cpu[1][0].norm()) < 1e-3


def test_cuda_bad_kernels_and_empty_inputs():
    scene = make_scene("degenerate", n=50, seed=3).to(device="cuda", dtype=torch.float32)
    scene.means[:, 10] = torch.tensor([0.0, 0.0, 0.01], device="cuda")  # straddles the camera
    scene.precisions[:, 10] = torch.eye(3, device="cuda")
    scene.means[:, 11] = torch.tensor([0.0, 0.0, -3.0], device="cuda")  # behind it
    scene.precisions[:, 12] = torch.eye(3, device="cuda") * 1e-4  # covers every tile
    out = nbf_ext.render(*scene.args(), 8)
    torch.cuda.synchronize()
    for bad in range(5):
        assert not (out.indices == bad).any()
    ref = nbf_ext.render(*scene.to(device="cpu").args(), 8)
    assert_parity([o.cpu() for o in out], list(ref))
    empty = make_scene("anisotropic", n=0).to(device="cuda", dtype=torch.float32)
    m = empty.means.requires_grad_()
    out = nbf_ext.render(m, empty.precisions, empty.features, empty.intrinsics, (17, 18), 3)
    out.features.sum().backward()
    assert (out.indices == -1).all() and (out.features == 0).all()


def test_cuda_rejects_float64_with_a_clear_error():
    scene = make_scene("anisotropic").to(device="cuda")
    with pytest.raises(ValueError, match="float32"):
        nbf_ext.render(*scene.args(), 4)


def test_cuda_splat_matches_cpu():
    scene = make_scene("overlapping", b=3, n=80, h=40, w=50, seed=1, dtype=torch.float32)
    out = nbf_ext.render(*scene.args(), 6)
    img = torch.randn(3, 40, 50, 33)
    cpu = nbf_ext.splat(out.indices, out.weights, img, 80)
    gpu = nbf_ext.splat(out.indices.cuda(), out.weights.cuda(), img.cuda(), 80)
    for a, b in zip(gpu, cpu):
        assert torch.allclose(a.cpu(), b, rtol=1e-5, atol=1e-5)


def test_cuda_deterministic_mode_is_bitwise_repeatable():
    scene = big_scene(n=5000, b=2, size=96)
    torch.use_deterministic_algorithms(True)
    try:
        runs = [render_grads(scene, 10, "cuda") for _ in range(3)]
    finally:
        torch.use_deterministic_algorithms(False)
    for out, grads in runs[1:]:
        assert all(torch.equal(a, b) for a, b in zip(out, runs[0][0]))
        assert all(torch.equal(a, b) for a, b in zip(grads, runs[0][1]))
    nondet = render_grads(scene, 10, "cuda")
    assert_parity(nondet[0], runs[0][0], nondet[1], runs[0][1], agree=1.0)


def test_cuda_graph_capture_of_forward_and_backward_replays_to_eager():
    scene = make_scene("body", b=4, n=858, d=64, h=80, w=80, seed=0, dtype=torch.float32).to(device="cuda")
    means = scene.means.clone().requires_grad_()
    static_cot = torch.randn(4, 80, 80, 64, device="cuda")

    def step():
        means.grad = None
        out = nbf_ext.render(means, scene.precisions, scene.features, scene.intrinsics, (80, 80), 10)
        (out.features * static_cot).sum().backward()
        return out.features

    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        for _ in range(3):  # warm up the allocator and autograd outside the capture
            step()
    torch.cuda.current_stream().wait_stream(s)
    graph = torch.cuda.CUDAGraph()
    means.grad = None
    with torch.cuda.graph(graph):
        static_out = nbf_ext.render(means, scene.precisions, scene.features, scene.intrinsics, (80, 80), 10).features
        (static_out * static_cot).sum().backward()
    with torch.no_grad():
        means.add_(0.01 * torch.randn_like(means))
    graph.replay()
    torch.cuda.synchronize()
    graph_out, graph_grad = static_out.clone(), means.grad.clone()
    eager_out = step()
    assert torch.equal(graph_out, eager_out)
    # Atomic accumulation order differs between runs: float32 rounding only.
    assert torch.allclose(graph_grad, means.grad, rtol=1e-4, atol=1e-4 * float(means.grad.abs().max()))


def test_cuda_misaligned_feature_rows_fall_back_from_float4():
    scene = make_scene("overlapping", b=2, n=50, d=8, h=30, w=30, seed=3, dtype=torch.float32).to(device="cuda")
    # A contiguous view starting one element into its storage: rows are not 16-byte aligned.
    buf = torch.empty(50 * 8 + 1, device="cuda")
    feats = buf[1:].view(50, 8)
    feats.copy_(scene.features)
    assert feats.is_contiguous() and feats.data_ptr() % 16 != 0
    a = nbf_ext.render(scene.means, scene.precisions, feats, scene.intrinsics, (30, 30), 5)
    b = nbf_ext.render(*scene.args(), 5)
    assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_cuda_deterministic_backward_ignores_slots_after_a_gap():
    scene = make_scene("overlapping", b=1, n=20, h=8, w=8, seed=1, dtype=torch.float32).to(device="cuda")
    out = nbf_ext.render(*scene.args(), 4)
    idx = out.indices.clone()
    idx[..., 0] = -1  # caller-made gap: the valid prefix is empty, later slots must not count
    gw = torch.randn_like(out.weights)
    args = (scene.means, scene.precisions, scene.features, scene.intrinsics, idx, out.weights, None, gw, 1.0, False,
            True, True)
    det = torch.ops.nbf.render_backward(*args, True)
    atomic = torch.ops.nbf.render_backward(*args, False)
    assert torch.equal(det[0], torch.zeros_like(det[0])) and torch.equal(atomic[0], det[0])
    # The feature gradient ignores them too, as on the CPU.
    gf = torch.randn(*out.weights.shape[:3], scene.features.shape[-1], device="cuda")
    fargs = (scene.means, scene.precisions, scene.features, scene.intrinsics, idx, out.weights, gf, None, 1.0, True,
             False, False, False)
    g_feat = torch.ops.nbf.render_backward(*fargs)[2]
    cpu = torch.ops.nbf.render_backward(*(t.cpu() if isinstance(t, torch.Tensor) else t for t in fargs))[2]
    assert torch.equal(g_feat, torch.zeros_like(g_feat)) and torch.equal(cpu, torch.zeros_like(cpu))


def test_cuda_splat_backward_skips_out_of_range_slots():
    idx = torch.tensor([0, 1, 7, -1], dtype=torch.int32, device="cuda").view(1, 2, 2, 1)
    w = torch.ones(1, 2, 2, 1, device="cuda", requires_grad=True)
    img = torch.ones(1, 2, 2, 3, device="cuda")
    sums, wsum = nbf_ext.splat(idx, w, img, 2)
    wsum.sum().backward()
    assert torch.equal(wsum, torch.ones(1, 2, device="cuda"))
    assert torch.equal(w.grad.flatten(), torch.tensor([1.0, 1.0, 0.0, 0.0], device="cuda"))


@pytest.mark.parametrize("mode", ["lists", "scan"])
def test_cuda_binning_modes_agree_on_the_body_and_a_large_scene(mode, monkeypatch):
    scenes = [make_scene("body", b=2, n=858, d=16, h=80, w=80, seed=0, dtype=torch.float32),
              big_scene(n=20_000, b=1, size=128)]
    for scene in scenes:
        sc = scene.to(device="cuda")
        auto = nbf_ext.render(*sc.args(), 10)
        monkeypatch.setenv("NBF_CUDA_BINNING", mode)
        forced = nbf_ext.render(*sc.args(), 10)
        monkeypatch.delenv("NBF_CUDA_BINNING")
        assert all(torch.equal(x, y) for x, y in zip(auto, forced))


def _grads_of(scene, k, grads, deterministic=False):
    torch.use_deterministic_algorithms(deterministic)
    try:
        return render_grads(scene, k, "cuda", grads=grads)[1]
    finally:
        torch.use_deterministic_algorithms(False)


@pytest.mark.parametrize("deterministic", [False, True])
def test_cuda_gradient_subsets_match_the_full_gradient(deterministic):
    # Means alone reduce 3 sums per kernel instead of 9: the same values. Deterministic mode
    # sums in the same order either way (bitwise); atomics only up to float32 reordering.
    scene = make_scene("body", b=2, n=858, d=16, h=80, w=80, seed=1, dtype=torch.float32)
    full = _grads_of(scene, 10, ("means", "precisions", "features"), deterministic)
    for subset in (("means",), ("precisions",), ("features",)):
        part = _grads_of(scene, 10, subset, deterministic)
        for name, g_full, g in zip(("means", "precisions", "features"), full, part):
            if name not in subset:
                assert g is None
            elif deterministic or name == "features":
                assert torch.equal(g, g_full), name
            else:
                assert torch.allclose(g, g_full, rtol=1e-4, atol=1e-5 * float(g_full.abs().max())), name


@pytest.mark.parametrize("k", [1, 4, 10, 16, 32])
@pytest.mark.parametrize("cotangent", ["both", "weights"])
def test_cuda_deterministic_backward_agrees_with_the_atomic_one(k, cotangent):
    # Deterministic mode writes one contribution per slot and sums them in slot order; the
    # atomic mode merges lane runs and reduces per tile in shared memory: the same terms in
    # another order, equal to float32 rounding (rtol 1e-4 as the other float32 gradient
    # comparisons). Unbinned, the backward ranks its own tiles instead of taking the forward's
    # order: the same sums again. Partial warp blocks at the borders (37 x 45), per-image
    # features, scalar channels (D = 9), and the body at D = 32.
    scenes = [make_scene("overlapping", b=2, n=120, d=9, h=37, w=45, seed=k, shared=False, dtype=torch.float32),
              make_scene("body", b=2, n=858, d=32, h=80, w=80, seed=2, dtype=torch.float32),
              adversarial_scene(0, dtype=torch.float32)]
    for scene in scenes:
        sc = scene.to(device="cuda")
        out = nbf_ext.render(*sc.args(), k)
        gen = torch.Generator().manual_seed(k)
        cw = torch.randn(out.weights.shape, generator=gen).cuda()
        cf = torch.randn(out.features.shape, generator=gen).cuda() if cotangent == "both" else None

        def grads(deterministic, binning=True):
            ts = [t.clone().requires_grad_(True) for t in sc.args()[:3]]
            torch.use_deterministic_algorithms(deterministic)
            try:
                o = nbf_ext.render(*ts, sc.intrinsics, sc.image_size, k, binning=binning)
                loss = (o.weights * cw).sum() + ((o.features * cf).sum() if cf is not None else 0)
                loss.backward()
            finally:
                torch.use_deterministic_algorithms(False)
            return [t.grad for t in ts]

        atomic = grads(False)
        for other in (grads(True), grads(False, binning=False)):
            for g, h in zip(atomic, other):
                assert torch.allclose(g, h, rtol=1e-4, atol=1e-5 * float(h.abs().max()))


@pytest.mark.parametrize("mode", ["lists", "scan"])
def test_cuda_binning_paths_change_nothing(mode, monkeypatch):
    # Tile lists (with depth-ordered traversal and early stops), the scan of all rectangles and
    # no binning at all select the same slots and composite them the same way: bitwise equal.
    # A non-square tile grid too (48 x 80: 3 x 5 tiles), so a swapped tiles_x / tiles_y shows;
    # 4000 kernels on a 32 x 32 image put more than 2048 in a tile (lists stream them unsorted);
    # K from 1 to 32, an odd D.
    scenes = [make_scene("body", b=2, n=858, d=16, h=80, w=80, seed=3, dtype=torch.float32),
              make_scene("anisotropic", b=3, n=300, d=9, h=48, w=80, seed=4, dtype=torch.float32, shared=False),
              big_scene(n=20_000, b=1, size=128), big_scene(n=4000, b=1, size=32, seed=4), adversarial_scene(0)]
    for scene in scenes:
        sc = scene.to(device="cuda", dtype=torch.float32)
        for k, kw in ((1, {}), (4, {}), (10, {}), (16, {}), (32, {}), (10, dict(cutoff=2.0)), (10, dict(near=-1.0))):
            plain = nbf_ext.render(*sc.args(), k, binning=False, **kw)
            monkeypatch.setenv("NBF_CUDA_BINNING", mode)
            binned = nbf_ext.render(*sc.args(), k, **kw)
            monkeypatch.delenv("NBF_CUDA_BINNING")
            assert all(torch.equal(x, y) for x, y in zip(binned, plain)), (k, kw)


def test_cuda_backward_with_the_forward_state_matches_without():
    # The forward hands its packed kernels and tile order to the backward (the autograd function
    # does); the backward without them packs and ranks again. Same gradients: bitwise in
    # deterministic mode, up to the order of float32 atomics otherwise. The order is a
    # permutation of the tiles, busiest first.
    sc = make_scene("body", b=3, n=858, d=32, h=80, w=80, seed=5, dtype=torch.float32).to(device="cuda")
    fwd = (sc.means, sc.precisions, sc.features, sc.intrinsics, 80, 80, 10, nbf_ext.DEFAULT_CUTOFF, 0.0, 1.0, 16, True)
    _, w, idx, packed, order = torch.ops.nbf.render_forward(*fwd)
    tiles = 3 * 5 * 5
    assert packed.shape == (3, 858, 12) and order.shape == (tiles,) and order.dtype == torch.int32
    assert torch.equal(order.sort().values, torch.arange(tiles, dtype=torch.int32, device="cuda"))
    # busiest first: the order is not the identity for a body in the middle of the image
    assert not torch.equal(order, torch.arange(tiles, dtype=torch.int32, device="cuda"))
    gen = torch.Generator(device="cuda").manual_seed(0)
    g_f = torch.randn(3, 80, 80, 32, device="cuda", generator=gen)
    g_w = torch.randn(w.shape, device="cuda", generator=gen)
    for det in (True, False):
        bwd = (sc.means, sc.precisions, sc.features, sc.intrinsics, idx, w, g_f, g_w, 1.0, True, True, True, det)
        own = torch.ops.nbf.render_backward(*bwd)
        given = torch.ops.nbf.render_backward(*bwd, packed, order)
        for g, h in zip(given, own):
            if det:
                assert torch.equal(g, h)
            else:
                assert torch.allclose(g, h, rtol=1e-4, atol=1e-5 * float(h.abs().max()))
    # State of other inputs is refused with a clear error, not used.
    with pytest.raises(ValueError, match="packed"):
        torch.ops.nbf.render_backward(*bwd, packed[:2], order)
    with pytest.raises(ValueError, match="tile_order"):
        torch.ops.nbf.render_backward(*bwd, packed, order.long())


@pytest.mark.parametrize("binning", [True, False])
def test_cuda_autograd_hands_the_forward_state_to_the_backward(binning):
    # Through nbf_ext.render, a forward + backward packs the kernels once and ranks the tiles
    # once (both in the forward; kernel names from the profiler). Unbinned, the forward ranks
    # nothing and the backward ranks its own slot counts.
    sc = make_scene("body", b=2, n=858, d=16, h=80, w=80, seed=6, dtype=torch.float32).to(device="cuda")
    means = sc.means.clone().requires_grad_()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
        out = nbf_ext.render(means, sc.precisions, sc.features, sc.intrinsics, sc.image_size, 10, binning=binning)
        out.features.square().sum().backward()
        torch.cuda.synchronize()
    names = [e.name for e in prof.events()]  # the kernels appear once each, by their C++ names
    count = lambda key: sum(key in n for n in names)  # noqa: E731
    assert count("prepare_kernels") == 1, names
    assert count("count_tile_slots") == (0 if binning else 1), names
    assert count("rank_tiles") == 1, names
