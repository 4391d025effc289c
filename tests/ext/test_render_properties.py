"""Property-based checks (hypothesis): random shapes, K, D, cutoffs and degenerate kernels,
compiled kernels against the pure-PyTorch reference in float64."""

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import nbf_ext
from scenes import anisotropic_precisions

pytestmark = pytest.mark.skipif(not nbf_ext.has_extension(), reason="compiled extension not built")


@st.composite
def scenes(draw):
    b = draw(st.integers(1, 2))
    n = draw(st.integers(0, 14))
    h, w = draw(st.integers(1, 9)), draw(st.integers(1, 9))
    k = draw(st.integers(1, 32))
    d = draw(st.integers(1, 5))
    seed = draw(st.integers(0, 2**31 - 1))
    gen = torch.Generator().manual_seed(seed)
    depth = draw(st.floats(-0.5, 4.0)) + 2.0 * torch.rand(b, n, 1, generator=gen, dtype=torch.float64)
    xy = (torch.rand(b, n, 2, generator=gen, dtype=torch.float64) * 2 - 1) * draw(st.floats(0.05, 1.5)) * depth.abs().clamp(min=0.2)
    means = torch.cat([xy, depth], -1)
    prec = anisotropic_precisions(b, n, gen, torch.float64, 0.05, draw(st.floats(0.06, 1.0)))
    # Degenerate kernels: NaN/inf centres and precisions, negative or singular precisions.
    for i in range(n):
        kind = draw(st.sampled_from(["ok"] * 6 + ["nan_mu", "inf_a", "neg", "zero"]))
        if kind == "nan_mu":
            means[:, i, 0] = math.nan
        elif kind == "inf_a":
            prec[:, i, 1, 1] = math.inf
        elif kind == "neg":
            prec[:, i] = -prec[:, i]
        elif kind == "zero":
            prec[:, i] = 0.0
    shared = draw(st.booleans())
    feats = torch.randn((n, d) if shared else (b, n, d), generator=gen, dtype=torch.float64)
    f = draw(st.floats(2.0, 20.0))
    intr = torch.tensor([[f, f * draw(st.floats(0.7, 1.4)), w / 2, h / 2]], dtype=torch.float64).repeat(b, 1)
    kw = dict(
        max_kernels_per_pixel=k,
        cutoff=draw(st.floats(0.5, 60.0)),
        near=draw(st.floats(-1.0, 3.0)),
        absorptivity=draw(st.floats(0.0, 3.0)),
    )
    return (means, prec, feats, intr, (h, w)), kw


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_matches_reference_on_random_scenes(case):
    args, kw = case
    out = nbf_ext.render(*args, **kw)
    ref = nbf_ext.render_reference(*args, **kw)
    assert torch.equal(out.indices, ref.indices)
    # float64 on both sides; values are O(1) sums of at most 32 slot weights.
    assert torch.allclose(out.weights, ref.weights, rtol=1e-10, atol=1e-12)
    assert torch.allclose(out.features, ref.features, rtol=1e-10, atol=1e-12)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_gradients_match_reference_on_random_scenes(case):
    (means, prec, feats, intr, size), kw = case
    grads = []
    for fn in (nbf_ext.render, nbf_ext.render_reference):
        m, p, f = (t.clone().requires_grad_() for t in (means, prec, feats))
        out = fn(m, p, f, intr, size, **kw)
        gen = torch.Generator().manual_seed(0)
        loss = (out.features * torch.randn(out.features.shape, generator=gen, dtype=torch.float64)).sum()
        loss = loss + (out.weights * torch.randn(out.weights.shape, generator=gen, dtype=torch.float64)).sum()
        loss.backward()
        grads.append([m.grad, p.grad, f.grad])
    for g, r in zip(*grads):
        assert torch.isfinite(g).all()
        # float64; the scale term keeps the check relative where gradients reach ~1e3.
        scale = float(r.abs().max()) if r.numel() else 0.0
        assert torch.allclose(g, r, rtol=1e-8, atol=1e-10 * (1 + scale))
