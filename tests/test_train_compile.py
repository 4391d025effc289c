"""The compiled training step: off on the CPU, a failed compile falls back to eager, and the
network (context stage included) traces as one graph, which is what lets inductor fuse it."""

import warnings

import pytest
import torch

from nbf.model import NBFNet, NetConfig
from nbf.train import Trainer

from train_fixtures import CachedSamples, tiny_config

warnings.filterwarnings("ignore", message="nbf.model: torchvision does not import")


def test_compile_is_ignored_on_the_cpu_and_a_failure_falls_back(tmp_path):
    cfg = tiny_config(compile=True)
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(32, 4), show_progress=False)
    assert tr._compiled is None  # CPU: eager
    image = torch.randn(2, 3, 32, 32)
    tr.net.eval()
    want = tr.net(image)

    def broken(_):
        raise RuntimeError("no compiler here\nsecond line")

    tr._compiled = broken
    with pytest.warns(RuntimeWarning, match="torch.compile failed .*no compiler here"):
        got = tr.forward(image)
    assert tr._compiled is None
    assert torch.equal(got.features, want.features)
    # once a compiled forward has returned, its later errors are the run's, not a fallback
    tr._compiled, tr._compile_ok = broken, True
    with pytest.raises(RuntimeError, match="no compiler"):
        tr.forward(image)


def test_the_context_network_traces_as_one_graph():
    torch.manual_seed(0)
    net = NBFNet(NetConfig(feature_dim=8, head_hidden=16, head_grid=2, context_layers=1,
                           context_dim=16, context_heads=2))
    x = torch.randn(2, 3, 64, 64)
    ref = net(x)
    # fullgraph: any graph break is an error; aot_eager runs the traced graph without inductor
    out = torch.compile(net, backend="aot_eager", fullgraph=True, dynamic=False)(x)
    # the same float32 operations, traced: equal to rounding (BatchNorm in train mode)
    assert torch.allclose(out.features, ref.features, atol=1e-5)
    assert torch.allclose(out.pose6d, ref.pose6d, atol=1e-5)
    out.features.sum().backward()
    assert net.unet.context.blocks[0].qkv.weight.grad is not None
