"""FitConfig(compile=True): the torch.compile'd step against the eager one, on test_fit's
oracle scene (a 200-kernel NBV, 40 x 40 feature maps, D = 16, B = 2). Its own file: the CPU
compile takes about a minute, and the GPU call runs it apart from the other CUDA tests."""

import pytest
import torch

from nbf.body import load_template
from nbf.body.rotations import matrix_to_rot6d
from nbf.fit import FitConfig, Fitter, Stage
from nbf.fit.priors import project
from nbf.nbv import NeuralBodyVolume
from test_fit import observe, perturbed_init, scene  # noqa: F401  (scene: the fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


# the prior terms the default step leaves out: keypoints (passed below) and rotation anchors
EXTRA_TERMS = dict(anchor_orient_weight=0.1, anchor_pose_weight=0.01)


def _compiled_against_eager(scene, dev, graph, extra_terms=False):
    """Traces and fits of a short schedule, FitConfig(compile=True) vs the eager step;
    ``extra_terms``: with the keypoint prior (the true joints projected) and the anchors."""
    from torch._dynamo.utils import counters

    nbv = NeuralBodyVolume.from_body_model(load_template(), num_kernels=200).to(dev)
    feats, _, joints = observe(scene, scene["go"], scene["bp"], scene["tr"])
    bp0, tr0 = perturbed_init(scene)
    args = [t.to(dev) for t in (feats, scene["K"], scene["go"], bp0)]
    kp = None
    if extra_terms:
        uv = project(joints, scene["K"])
        kp = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1).to(dev)
    stages = (Stage(2, ("global_orient", "transl")), Stage(3, ("global_orient", "body_pose")))
    out = {}
    # a fresh cache: an earlier test's compiled update of the same shapes would be reused and
    # leave this one's graphs uncounted
    torch._dynamo.reset()
    counters.clear()
    for compiled in (False, True):
        cfg = FitConfig(stages=stages, cuda_graph=graph, compile=compiled,
                        **(EXTRA_TERMS if extra_terms else {}))
        fitter = Fitter(nbv, scene["bank"].to(dev), scene["bg"].to(dev), cfg)
        out[compiled] = fitter.fit(*args, None, tr0.to(dev), keypoints=kp)
    # the objective (NBV, render, likelihood, priors) and the update each trace as one graph:
    # a graph break would leave the step's operations unfused, one kernel each, as eager
    assert not counters["graph_break"], dict(counters["graph_break"])
    assert counters["stats"]["unique_graphs"] >= 2
    # fused kernels sum in another order: float32 rounding, ~1e-6 relative per step,
    # compounded over 5 Adam steps (the same bound as the graph-captured test)
    assert torch.allclose(out[True].loss_trace, out[False].loss_trace, atol=1e-4)
    assert torch.allclose(matrix_to_rot6d(out[True].body_pose),
                          matrix_to_rot6d(out[False].body_pose), atol=1e-4)
    assert torch.allclose(out[True].transl, out[False].transl, atol=1e-4)
    return out


def test_compiled_steps_equal_eager_steps(scene):
    out = _compiled_against_eager(scene, torch.device("cpu"), graph=False)
    # and they moved: a compiled step that did nothing would match a zero-step fit
    assert not torch.allclose(out[True].loss_trace[0], out[True].loss_trace[-1], atol=1e-4)


def test_the_compiled_step_graph_returns_the_loss_alone(scene):
    # Every differentiable output of a compiled graph gets a gradient in its backward, zeros
    # when unused: the step's graph must not return the render or the likelihood's maps
    outputs = []

    def record(gm, example_inputs):
        out = next(n for n in gm.graph.nodes if n.op == "output")
        outputs.append(len(torch.utils._pytree.tree_leaves(out.args)))
        return gm.forward

    nbv = NeuralBodyVolume.from_body_model(load_template(), num_kernels=200)
    fitter = Fitter(nbv, scene["bank"], scene["bg"], FitConfig(stages=(Stage(1, ("transl",)),)))
    fitter._step_objective = torch.compile(fitter.step_loss, backend=record, dynamic=False)
    feats, _, _ = observe(scene, scene["go"], scene["bp"], scene["tr"])
    bp0, tr0 = perturbed_init(scene)
    torch._dynamo.reset()
    fitter.fit(feats, scene["K"], scene["go"], bp0, None, tr0)
    assert outputs == [1]


def test_compiled_steps_with_keypoints_and_anchors_equal_eager_steps(scene):
    # the keypoint prior and the anchors in the step: no graph break either
    torch._dynamo.reset()
    _compiled_against_eager(scene, torch.device("cpu"), graph=False, extra_terms=True)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("extra_terms", [True, False])
def test_compiled_graph_captured_steps_equal_eager_steps(scene, extra_terms):
    _compiled_against_eager(scene, torch.device("cuda"), graph=True, extra_terms=extra_terms)
