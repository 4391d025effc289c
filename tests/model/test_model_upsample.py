"""The U-Net's ×2 bilinear upsampling as the compiled step writes it: the same values and
gradients as the library's ``F.interpolate(..., mode="bilinear", align_corners=False)``."""

import pytest
import torch
import torch.nn.functional as F

from nbf.model.unet import _double, upsample_bilinear


@pytest.mark.parametrize("shape", [(2, 3, 5, 7), (1, 4, 10, 10), (2, 2, 1, 3)])
def test_the_written_out_doubling_is_the_library_bilinear(shape):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(*shape, dtype=torch.float64, generator=g, requires_grad=True)
    size = (2 * shape[2], 2 * shape[3])
    ref = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    got = _double(_double(x, -1), -2)
    up = torch.randn(ref.shape, dtype=torch.float64, generator=g)
    (g_ref,) = torch.autograd.grad(ref, x, up)
    (g_got,) = torch.autograd.grad(got, x, up)
    # float64: the same weights (3/4, 1/4) summed in another order, a few ulps apart
    assert torch.allclose(got, ref, atol=1e-12, rtol=0)
    assert torch.allclose(g_got, g_ref, atol=1e-12, rtol=0)


def test_compiled_and_eager_upsampling_agree_and_other_sizes_use_the_library(monkeypatch):
    import nbf.model.unet as U

    calls = []
    written = U._double

    def counted(x, dim):
        calls.append(dim)
        return written(x, dim)

    monkeypatch.setattr(U, "_double", counted)
    x = torch.randn(2, 3, 4, 6).to(memory_format=torch.channels_last)
    eager = upsample_bilinear(x, (8, 12))  # eagerly: the library op
    assert calls == []
    compiled = torch.compile(upsample_bilinear, backend="aot_eager", fullgraph=True)
    out = compiled(x, (8, 12))  # the written-out path
    assert calls == [-1, -2]
    assert torch.allclose(out, eager, atol=1e-6)  # float32, sums of two products
    assert out.is_contiguous(memory_format=torch.channels_last)
    odd = compiled(x, (9, 12))  # not a ×2: the library op, also when compiled
    assert torch.allclose(odd, F.interpolate(x, size=(9, 12), mode="bilinear",
                                             align_corners=False), atol=1e-6)
