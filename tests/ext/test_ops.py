"""The ops as PyTorch sees them: dispatcher schemas, fake kernels (opcheck), torch.compile."""

import pytest
import torch

import nbf_ext
from scenes import make_scene

pytestmark = pytest.mark.skipif(not nbf_ext.has_extension(), reason="compiled extension not built")


def devices():
    out = ["cpu"]
    if torch.cuda.is_available() and nbf_ext.has_cuda_kernels():
        out.append("cuda")
    return out


@pytest.mark.parametrize("device", devices())
def test_opcheck_all_ops(device):
    dtype = torch.float32
    sc = make_scene("overlapping", b=2, n=20, h=9, w=11, seed=0, dtype=dtype).to(device=device)
    fwd_args = (sc.means, sc.precisions, sc.features, sc.intrinsics, 9, 11, 4, 23.0, 0.0, 1.0, 16, True)
    torch.library.opcheck(torch.ops.nbf.render_forward.default, fwd_args)
    _, w, idx, packed, order = torch.ops.nbf.render_forward(*fwd_args)
    g_f = torch.randn(2, 9, 11, sc.features.shape[-1], device=device)
    g_w = torch.randn_like(w)
    bwd_args = (sc.means, sc.precisions, sc.features, sc.intrinsics, idx, w, g_f, g_w, 1.0, True, True, True, True)
    torch.library.opcheck(torch.ops.nbf.render_backward.default, bwd_args)
    if device == "cuda":  # with the forward's state, as the autograd function calls it
        torch.library.opcheck(torch.ops.nbf.render_backward.default, bwd_args + (packed, order))
    else:
        assert packed.numel() == 0 and order.numel() == 0
    torch.library.opcheck(torch.ops.nbf.splat_forward.default, (idx, w, g_f, 20))


def test_torch_compile_traces_render_and_its_backward():
    sc = make_scene("anisotropic", seed=1, dtype=torch.float32)

    def loss_fn(means, prec, feats, intr):
        out = nbf_ext.render(means, prec, feats, intr, sc.image_size, 4)
        return (out.features**2).sum() + out.weights.sum()

    compiled = torch.compile(loss_fn, backend="aot_eager", fullgraph=True)
    grads = []
    for fn in (loss_fn, compiled):
        m = sc.means.clone().requires_grad_()
        loss = fn(m, sc.precisions, sc.features, sc.intrinsics)
        loss.backward()
        grads.append((loss.detach(), m.grad))
    assert torch.equal(grads[0][0], grads[1][0])
    assert torch.equal(grads[0][1], grads[1][1])
