"""feature_moments: <Φ_o, f> and |Φ_o|² of rendered feature blocks, from a render's slots,
against the reference that forms the blocks outright."""

import pytest
import torch

import nbf_ext
from nbf_ext import feature_moments, feature_moments_reference

pytestmark = pytest.mark.skipif(not nbf_ext.has_extension(), reason="compiled extension not built")
CUDA = torch.cuda.is_available() and nbf_ext.has_cuda_kernels()


def slots(b=2, h=3, w=4, k=5, n=7, o=3, d=70, seed=0, dtype=torch.double):
    """Random slots with empty ones anywhere (not only a suffix), one pixel with none; d = 70
    spans two 64-channel chunks of the CUDA kernel, one of them partial."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(-1, n, (b, h, w, k), generator=g, dtype=torch.int32)
    idx[0, 0, 0] = -1
    wts = torch.rand(b, h, w, k, generator=g, dtype=dtype)
    bank = torch.randn(n, o, d, generator=g, dtype=dtype)
    target = torch.randn(b, h, w, d, generator=g, dtype=dtype)
    return idx, wts, bank, target


def blocks_slot_by_slot(idx, wts, bank):
    """Φ [B, H, W, O, D] as a renderer composites it, one slot at a time (independent of the
    reference's gather)."""
    phi = torch.zeros(*idx.shape[:3], *bank.shape[1:], dtype=bank.dtype)
    for s in range(idx.shape[-1]):
        used = idx[..., s] >= 0
        phi += (wts[..., s] * used)[..., None, None] * bank[idx[..., s].long().clamp_min(0)]
    return phi


def test_cpu_equals_the_blocks_moments_and_has_their_gradient():
    idx, wts, bank, target = slots()
    phi = blocks_slot_by_slot(idx, wts, bank)
    dot, sq = feature_moments(idx, wts, bank, target)
    # float64 sums of at most 5 x 70 terms of size ~1: agreement to 1e-12 leaves room for
    # summation order only
    assert torch.allclose(dot, (phi * target[..., None, :]).sum(-1), atol=1e-12)
    assert torch.allclose(sq, (phi * phi).sum(-1), atol=1e-12)
    assert (dot[0, 0, 0] == 0).all() and (sq[0, 0, 0] == 0).all()
    ref = feature_moments_reference(idx, wts, bank, target)
    assert torch.allclose(dot, ref[0], atol=1e-12) and torch.allclose(sq, ref[1], atol=1e-12)
    w = wts.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: feature_moments(idx, x, bank, target), (w,))
    # one cotangent alone (the other is None in the backward)
    assert torch.autograd.gradcheck(lambda x: feature_moments(idx, x, bank, target)[1], (w,))


def test_empty_slots_get_no_gradient():
    idx, wts, bank, target = slots(seed=1)
    w = wts.clone().requires_grad_()
    dot, sq = feature_moments(idx, w, bank, target)
    (dot.sum() + sq.sum()).backward()
    assert (w.grad[idx < 0] == 0).all() and (w.grad[idx >= 0] != 0).any()


def test_float32_cpu_matches_float64():
    idx, wts, bank, target = slots(seed=2)
    dot64, sq64 = feature_moments(idx, wts, bank, target)
    dot, sq = feature_moments(idx, wts.float(), bank.float(), target.float())
    # float32 (2^-24 relative) over ~350 products of unit-size terms: a few 1e-5 absolute
    assert torch.allclose(dot.double(), dot64, atol=1e-4, rtol=1e-5)
    assert torch.allclose(sq.double(), sq64, atol=1e-4, rtol=1e-5)


def test_bad_inputs_name_the_argument():
    idx, wts, bank, target = slots()
    with pytest.raises(ValueError, match="differentiable in weights only"):
        feature_moments(idx, wts, bank.clone().requires_grad_(), target)
    with pytest.raises(ValueError, match="target"):
        feature_moments(idx, wts, bank, target[..., :5])
    with pytest.raises(ValueError, match="features"):
        feature_moments(idx, wts, bank[:, 0], target)
    with pytest.raises(ValueError, match="weights"):
        feature_moments(idx, wts[..., :2], bank, target)
    bad = idx.clone()
    bad[1, 2, 3, 0] = bank.shape[0]  # one past the bank
    with pytest.raises(ValueError, match="kernel index >= N"):
        feature_moments(bad, wts, bank, target)


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if CUDA else []))
def test_opcheck(device):
    idx, wts, bank, target = (t.to(device) for t in slots(dtype=torch.float32))
    torch.library.opcheck(torch.ops.nbf.feature_moments_forward.default, (idx, wts, bank, target))
    g = torch.randn(*idx.shape[:3], bank.shape[1], device=device)
    torch.library.opcheck(torch.ops.nbf.feature_moments_backward.default, (idx, wts, bank, target, g, g.flip(0)))
    torch.library.opcheck(torch.ops.nbf.feature_moments_backward.default, (idx, wts, bank, target, None, g))


def test_torch_compile_traces_it_and_its_backward():
    idx, wts, bank, target = slots(dtype=torch.float32)

    def fn(w):
        dot, sq = feature_moments(idx, w, bank, target)
        return (dot / sq.clamp_min(1e-6).sqrt()).sum()

    compiled = torch.compile(fn, backend="aot_eager", fullgraph=True)
    got = []
    for f in (fn, compiled):
        w = wts.clone().requires_grad_()
        loss = f(w)
        loss.backward()
        got.append((loss.detach(), w.grad))
    assert torch.equal(got[0][0], got[1][0]) and torch.equal(got[0][1], got[1][1])


@pytest.mark.cuda
@pytest.mark.skipif(not CUDA, reason="needs CUDA kernels and a GPU")
@pytest.mark.parametrize("k", [1, 10, 32])
@pytest.mark.parametrize("d", [6, 64, 70, 130])
def test_cuda_matches_float64(k, d):
    idx, wts, bank, target = slots(b=3, h=9, w=11, k=k, n=40, o=4, d=d, seed=k + d)
    dot64, sq64 = feature_moments(idx, wts, bank, target)
    g_dot = torch.randn_like(dot64)
    g_sq = torch.randn_like(sq64)
    w64 = wts.clone().requires_grad_()
    torch.autograd.backward(feature_moments(idx, w64, bank, target), (g_dot, g_sq))
    cu = [t.float().cuda() for t in (wts, bank, target, g_dot, g_sq)]
    w = cu[0].clone().requires_grad_()
    dot, sq = feature_moments(idx.cuda(), w, cu[1], cu[2])
    torch.autograd.backward((dot, sq), (cu[3], cu[4]))
    # float32 sums of up to 32 x 130 unit-size products, in another order than the CPU's:
    # relative 1e-5 and absolute 1e-3 cover their rounding (|values| up to ~1e3 for sq)
    assert torch.allclose(dot.double().cpu(), dot64, atol=1e-3, rtol=1e-5)
    assert torch.allclose(sq.double().cpu(), sq64, atol=1e-3, rtol=1e-5)
    assert torch.allclose(w.grad.double().cpu(), w64.grad, atol=1e-3, rtol=1e-5)
    assert (w.grad.cpu()[idx < 0] == 0).all()
