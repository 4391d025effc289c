"""Posing benchmark: NBV forward and forward + backward (and the body model, and a whole fitting
step with the render), eager against one CUDA graph replay.

    python bench/bench_posing.py --device cuda --out bench/results/posing_cuda.json
    python bench/bench_posing.py --device cpu --batch 4 --repeats 5     # a smoke run, eager only

Workloads at B = 32 (default), template NBV (858 kernels), axis-angle pose, β of 10:

* ``nbv_forward``: ``NeuralBodyVolume.forward``, no grad;
* ``nbv_forward_backward``: forward and the VJP of a fixed cotangent on means and precisions
  back to β, global orientation, body pose and translation (no loss kernels timed);
* ``body_forward``: ``BodyModel.forward`` (4,816 vertices), no grad;
* ``fit_step``: NBV forward + ``NeuralBodyVolume.render`` (D = 64, 80 × 80, K = 10) + a
  scalar loss + backward to the four parameter tensors: one fitting iteration without the
  optimizer.

CUDA times are medians (with quartiles and minimum) of ``--repeats`` calls timed with events
after warm-up; graphs are captured after a side-stream warm-up, as the PyTorch docs prescribe.
The JSON also records whether the replayed gradients equal the eager ones bit for bit.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import torch
import torch.nn.functional as F

from nbf import camera
from nbf.body import load_template
from nbf.nbv import NeuralBodyVolume

import _meta
import _timing

FEATURE_DIM, MAP_SIZE, SLOTS = 64, 80, 10
NUM_INPUT_SETS = 3  # eager calls rotate among these, so no call reuses the last one's buffers


def make_inputs(batch, device, seed):
    g = torch.Generator().manual_seed(seed)
    go = torch.tensor([math.pi, 0.0, 0.0]) + 0.2 * torch.randn(batch, 3, generator=g)
    wp = torch.tensor([0.8, 0.0, 0.1]) + 0.05 * torch.randn(batch, 3, generator=g)
    leaves = [0.5 * torch.randn(batch, 10, generator=g), go, 0.3 * torch.randn(batch, 69, generator=g),
              camera.weak_perspective_to_translation(wp)]
    return [t.to(device) for t in leaves]


class Timer:
    def __init__(self, device, repeats, warmup):
        self.cuda, self.repeats, self.warmup = device.type == "cuda", repeats, warmup

    def __call__(self, fn):
        return _timing.time_ms(fn, self.cuda, self.repeats, self.warmup)


class Workloads:
    """The timed functions, each taking the index of an input set."""

    def __init__(self, batch, device):
        bm = load_template()
        self.nbv = NeuralBodyVolume.from_body_model(bm).to(device)
        self.bm = bm.to(device)
        self.sets = [make_inputs(batch, device, s) for s in range(NUM_INPUT_SETS)]
        g = torch.Generator().manual_seed(100)
        n = self.nbv.num_kernels
        self.cot_means = torch.randn(batch, n, 3, generator=g).to(device)
        self.cot_prec = torch.randn(batch, n, 3, 3, generator=g).to(device)
        self.features = F.normalize(torch.randn(n, FEATURE_DIM, generator=g), dim=1).to(device)
        self.target = F.normalize(torch.randn(batch, MAP_SIZE, MAP_SIZE, FEATURE_DIM, generator=g), dim=-1).to(device)
        self.intrinsics = camera.feature_map_intrinsics(camera.crop_intrinsics(batch, device=device))

    def _pose(self, leaves):
        b, go, bp, t = leaves
        return self.nbv(betas=b, global_orient=go, body_pose=bp, transl=t)

    def nbv_forward(self, leaves):
        with torch.no_grad():
            return self._pose(leaves).means

    def body_forward(self, leaves):
        b, go, bp, t = leaves
        with torch.no_grad():
            return self.bm(betas=b, global_orient=go, body_pose=bp, transl=t).vertices

    def nbv_forward_backward(self, leaves):
        out = self._pose(leaves)
        return torch.autograd.grad((out.means, out.precisions), leaves, (self.cot_means, self.cot_prec))

    def fit_step(self, leaves):
        out = self._pose(leaves)
        r = self.nbv.render(out, self.features, self.intrinsics, (MAP_SIZE, MAP_SIZE), SLOTS)
        loss = 1.0 - (r.features * self.target).sum(-1).mean() + 0.1 * r.weights.sum(-1).mean()
        return torch.autograd.grad(loss, leaves)


GRADIENT_WORKLOADS = ("nbv_forward_backward", "fit_step")


def run(name, work, timer, cuda):
    fn = getattr(work, name)
    grad = name in GRADIENT_WORKLOADS
    leaf_sets = [[t.clone().requires_grad_(grad) for t in s] for s in work.sets]
    state = {"i": 0}

    def eager():
        state["i"] = (state["i"] + 1) % len(leaf_sets)
        return fn(leaf_sets[state["i"]])

    result = {"eager": timer(eager)}
    if cuda:
        static = [t.clone().requires_grad_(grad) for t in work.sets[0]]
        replay, out = _timing.capture(lambda: fn(static))
        result["graph"] = timer(replay)
        result["speedup"] = result["eager"]["median_ms"] / result["graph"]["median_ms"]
        result["graph_vs_eager"] = agreement(fn, replay, out, static, work.sets[1])
    return result


def agreement(fn, replay, graph_out, static, inputs):
    """Replay at new inputs against an eager call at the same inputs."""
    with torch.no_grad():
        for s, x in zip(static, inputs):
            s.copy_(x)
    replay()
    torch.cuda.synchronize()
    got = [graph_out] if isinstance(graph_out, torch.Tensor) else list(graph_out)
    ref = fn([x.clone().requires_grad_(s.requires_grad) for s, x in zip(static, inputs)])
    ref = [ref] if isinstance(ref, torch.Tensor) else list(ref)
    diffs = [float((a - b).abs().max() / b.abs().max().clamp_min(1e-30)) for a, b in zip(got, ref)]
    return {"bitwise": all(torch.equal(a, b) for a, b in zip(got, ref)),
            "max_diff_relative_to_largest": max(diffs)}


def metadata(device, batch):
    return {**_meta.run_info(device), "batch": batch}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=None, help="timed calls (default 100 CUDA, 10 CPU)")
    ap.add_argument("--only", default=None, help="comma-separated workload names")
    ap.add_argument("--out", default=None, help="JSON path (default bench/results/posing_<device>.json)")
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    cuda = device.type == "cuda"
    names = ["nbv_forward", "nbv_forward_backward", "body_forward", "fit_step"]
    if args.only:
        names = [n.strip() for n in args.only.split(",")]
    work = Workloads(args.batch, device)
    timer = Timer(device, args.repeats or (100 if cuda else 10), 10 if cuda else 2)
    report = {"meta": metadata(device, args.batch), "workloads": {}}
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                   f"posing_{device.type}.json")
    for name in names:
        report["workloads"][name] = run(name, work, timer, cuda)
        print(f"done {name}: {json.dumps(report['workloads'][name])}", file=sys.stderr, flush=True)
        _meta.write_json(out, report)  # after every workload: a run cut short keeps what it measured
    meta = report["meta"]
    print(f"\n{meta.get('gpu', meta.get('cpu'))}, torch {torch.__version__}, commit {meta['commit'][:10]}, B = {args.batch}")
    print(f"{'workload':<24}{'eager ms':>10}{'graph ms':>10}{'speed-up':>10}  graph = eager")
    for name, r in report["workloads"].items():
        g = r.get("graph", {}).get("median_ms")
        same = r.get("graph_vs_eager")
        same_s = ("bitwise" if same["bitwise"] else f"{same['max_diff_relative_to_largest']:.1e}") if same else "-"
        print(f"{name:<24}{r['eager']['median_ms']:10.3f}" + (f"{g:10.3f}{r['speedup']:9.1f}x" if g else f"{'-':>10}{'-':>10}")
              + f"  {same_s}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
