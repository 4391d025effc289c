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
    # once the compiled step has run, its later errors are the run's, not a fallback
    tr._compiled, tr._compile_ok = broken, True
    with pytest.raises(RuntimeError, match="no compiler"):
        tr.forward(image)
    # ... but a compiler's own failure on a later batch (a recompile) goes on eagerly
    from torch._dynamo.exc import InternalTorchDynamoError

    def recompile_fails(_):
        raise InternalTorchDynamoError("a guard failed and the recompile broke")

    tr._compiled, tr._compile_ok = recompile_fails, True
    with pytest.warns(RuntimeWarning, match="torch.compile failed at step 0 .*recompile broke"):
        got = tr.forward(image)
    assert tr._compiled is None and torch.equal(got.features, want.features)


def test_the_first_compiled_call_runs_both_ways_and_leaves_no_trace(tmp_path):
    """The compile check runs a forward and a backward (a backward that fails to compile
    falls back too) and restores the gradients and BatchNorm statistics it touched."""
    tr = Trainer(tiny_config(), tmp_path, dataset=CachedSamples(32, 4), show_progress=False)
    tr.net.train()
    image = torch.randn(2, 3, 32, 32)
    before = {k: v.clone() for k, v in tr.net.state_dict().items()}
    calls = []

    def eager(x):  # stands in for the compiled module: the same network
        calls.append(x.shape)
        return tr.net(x)

    tr._compiled = eager
    out = tr.forward(image)
    assert len(calls) == 2 and tr._compile_ok  # the check, then the call itself
    after = tr.net.state_dict()
    # the check's BatchNorm update was undone; the call's own forward made one update
    want = {k: v.clone() for k, v in before.items()}
    tr2 = Trainer(tiny_config(), tmp_path / "b", dataset=CachedSamples(32, 4),
                  show_progress=False)
    tr2.net.load_state_dict(want)
    tr2.net.train()
    ref = tr2.net(image)
    assert all(torch.equal(after[k], tr2.net.state_dict()[k]) for k in after)
    assert torch.equal(out.features, ref.features)
    assert all(p.grad is None for p in tr.net.parameters())

    class FailsBackward(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):
            return x.clone()

        @staticmethod
        def backward(ctx, g):
            raise RuntimeError("backward does not compile")

    def backward_fails(x):
        out = tr.net(x)
        return type(out)(features=FailsBackward.apply(out.features), pose6d=out.pose6d,
                         betas=out.betas, cam=out.cam)

    tr._compiled, tr._compile_ok = backward_fails, False
    tr.net.zero_grad(set_to_none=True)
    with pytest.warns(RuntimeWarning, match="torch.compile failed .*backward does not"):
        tr.forward(image)
    assert tr._compiled is None
    assert all(p.grad is None for p in tr.net.parameters())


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


def test_run_checks_the_compile_before_the_data_starts(tmp_path):
    """run() compiles (the check) on a blank batch of the run's shape before it asks for data,
    so the GPU engine's painting thread never compiles while the network does; the log says
    whether the step ran compiled."""
    import json

    cfg = tiny_config(steps=2, log_every=1)
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(32, 4), show_progress=False)
    order = []

    def compiled(x):  # stands in for the compiled module
        order.append(("compile", tuple(x.shape), float(x.abs().sum())))
        return tr.net(x)

    loader = tr._loader

    def recording_loader():
        order.append(("data",))
        return loader()

    tr._compiled, tr._loader = compiled, recording_loader
    tr.run()
    S = cfg.data.crop_size
    assert order[0] == ("compile", (cfg.batch_size, 3, S, S), 0.0)  # the blank check first
    assert order[1] == ("data",)
    recs = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["compiled"] for r in recs] == [True, True]
