"""Fitting throughput: images/s of the 120-step fit, one and two hypotheses, graph and eager.

    python bench/bench_fit.py --device cuda --batch 32 --out bench/results/fit_cuda.json
    python bench/bench_fit.py --device cpu --batch 2 --out bench/results/fit_cpu.json
    python bench/bench_fit.py --device cuda --batch 32 --compile --out bench/results/fit_cuda_compiled.json

Scene: the shipped template's NBV (858 kernels, O = 4), D = 64, 80 x 80 feature maps with
the feature-map intrinsics of a 320 px crop at f = 5000 (f' = 1250), the body about 35 m
away; oracle features (the bank rendered at a known pose plus noise), the init perturbed by
20 degrees on 8 joints and 0.2 m. Timed: the whole ``Fitter.fit`` call (flip check, 120 steps,
outputs) after a warm-up call that captures the graph; images/s = batch / median time.
The per-part split (NBV, render, likelihood, prior + optimiser, forward and backward) comes
from CUDA events in an eager run, wall clock on the CPU. With ``nbf.model`` importable, a
random-weight network forward is timed too (full inference = network + fit).
``--compile`` times the ``torch.compile``d step against the plain one in the same process.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from collections import defaultdict

import torch
import torch.nn.functional as F

import nbf_ext
from nbf import camera
from nbf.body import load_template
from nbf.body.rotations import axis_angle_to_matrix
from nbf.fit import FitConfig, Fitter
from nbf.nbv import NeuralBodyVolume

import _meta

SIZE, DIM = 80, 64
FOCAL, CROP = camera.DEFAULT_FOCAL, camera.DEFAULT_CROP_SIZE


def scene(batch, device, num_kernels, dim, size=SIZE):
    torch.manual_seed(0)
    nbv = NeuralBodyVolume.from_body_model(load_template(), num_kernels=num_kernels).to(device)
    N, O = nbv.num_kernels, nbv.num_orientations
    # a random bank sees depth, the shipped one does not: the timed fits use bank_depth=False,
    # so that they run the shipped fit's depth anchor
    bank = F.normalize(torch.randn(N, O, dim), dim=-1).to(device)
    bg = F.normalize(torch.randn(dim), dim=0).to(device)
    K = camera.feature_map_intrinsics(camera.crop_intrinsics(batch, FOCAL, CROP, device=device),
                                      CROP / size)
    go = axis_angle_to_matrix(torch.tensor([[math.pi, 0.0, 0.0]])).repeat(batch, 1, 1)
    aa = torch.randn(batch, 23, 3) * 0.15
    aa[:, 15, 2] -= 1.0
    aa[:, 16, 2] += 1.0
    tr = torch.tensor([[0.0, 0.2, 35.0]]).repeat(batch, 1)
    to = lambda t: t.to(device)  # noqa: E731
    go, bp, tr = to(go), to(axis_angle_to_matrix(aa)), to(tr)
    with torch.no_grad():
        out = nbv(global_orient=go, body_pose=bp, transl=tr)
        r = nbv.render(out, torch.einsum("bno,nod->bnd", out.orientation_weights, bank),
                       K, (size, size))
        m = r.weights.sum(-1, keepdim=True).clamp(0, 1)
        feats = m * F.normalize(r.features, dim=-1, eps=1e-6) + (1 - m) * bg
        feats = F.normalize(feats + 0.3 / math.sqrt(dim) * torch.randn_like(feats), dim=-1)
    aa0 = aa.clone()
    for j in (0, 1, 3, 4, 15, 16, 17, 18):
        aa0[:, j] += F.normalize(torch.randn(batch, 3), dim=-1) * math.radians(20)
    init = dict(global_orient=go, body_pose=to(axis_angle_to_matrix(aa0)), betas=None,
                transl=tr + torch.tensor([0.1, -0.1, 0.1], device=device))
    return nbv, bank, bg, feats.permute(0, 3, 1, 2).contiguous(), K, init


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_fit(fitter, feats, K, init, repeats, device):
    fitter.fit(feats, K, **init)  # warm-up: captures the graph
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        res = fitter.fit(feats, K, **init)
        sync(device)
        times.append(time.perf_counter() - t0)
    return _stats(times), res


def _stats(times):
    times = sorted(times)
    return {"median_s": statistics.median(times), "min_s": times[0], "max_s": times[-1],
            "repeats": len(times)}


class PartTimer:
    """Events (CUDA) or wall clock (CPU) at the fitter's marks and around the render,
    forward and backward (an identity autograd node per boundary records its backward)."""

    def __init__(self, device):
        self.cuda = device.type == "cuda"
        self.marks = []

    def __call__(self, name):
        if self.cuda:
            e = torch.cuda.Event(enable_timing=True)
            e.record()
            self.marks.append((name, e))
        else:
            self.marks.append((name, time.perf_counter()))

    def elapsed(self, a, b):
        return a.elapsed_time(b) if self.cuda else (b - a) * 1e3

    def parts(self):
        """Per-step milliseconds of each part, as lists over the steps."""
        sync(torch.device("cuda" if self.cuda else "cpu"))
        out, step = defaultdict(list), None
        for (n0, e0), (n1, e1) in zip(self.marks, self.marks[1:]):
            if n0 == "start":
                step = {}
            if step is None:
                continue
            step[f"{n0}->{n1}"] = self.elapsed(e0, e1)
            if n1 == "optimizer":
                for k, v in step.items():
                    out[k].append(v)
                step = None
        return out


class _Mark(torch.autograd.Function):
    @staticmethod
    def forward(ctx, timer, name, *xs):
        ctx.timer, ctx.name = timer, name
        return tuple(x.view_as(x) for x in xs)

    @staticmethod
    def backward(ctx, *grads):
        ctx.timer(ctx.name)
        return (None, None, *grads)


def instrumented_render(timer, render_fn):
    """``render_fn`` (a volume's bound ``render``) with timer marks around it."""
    def render(out, features, intrinsics, image_size, max_kernels_per_pixel=10):
        m, p, f = _Mark.apply(timer, "render_bwd_end", out.means, out.precisions, features)
        timer("render_fwd_start")
        r = render_fn(dataclasses.replace(out, means=m, precisions=p), f, intrinsics,
                      image_size, max_kernels_per_pixel)
        timer("render_fwd_end")
        feats, w = _Mark.apply(timer, "lik_bwd_end", r.features, r.weights)
        return nbf_ext.RenderOutput(feats, w, r.indices)
    return render


def breakdown(nbv, bank, bg, feats, K, init, device, two):
    """Median ms per step of each part in an eager run."""
    timer = PartTimer(device)
    fitter = Fitter(nbv, bank, bg,
                    FitConfig(cuda_graph=False, two_hypotheses=two, bank_depth=False))
    nbv.render = instrumented_render(timer, nbv.render)  # shadows the method, this nbv only
    try:
        fitter.fit(feats, K, **init)  # warm-up
        timer.marks.clear()
        fitter.timer = timer
        fitter.fit(feats, K, **init)
    finally:
        del nbv.render
    seg = {k: statistics.median(v) for k, v in timer.parts().items()}
    g = lambda *ks: sum(seg.get(k, 0.0) for k in ks)  # noqa: E731
    parts = {
        "nbv_forward": g("start->nbv"),
        "render_forward": g("render_fwd_start->render_fwd_end"),
        "likelihood_forward": g("nbv->render_fwd_start", "render_fwd_end->likelihood"),
        "prior_forward": g("likelihood->prior"),
        "likelihood_backward": g("prior->lik_bwd_end"),
        "render_backward": g("lik_bwd_end->render_bwd_end"),
        "nbv_prior_backward": g("render_bwd_end->backward"),
        "optimizer": g("backward->optimizer"),
    }
    parts["step_total"] = sum(parts.values())
    grouped = {
        "nbv": parts["nbv_forward"] + parts["nbv_prior_backward"],
        "render": parts["render_forward"] + parts["render_backward"],
        "likelihood": parts["likelihood_forward"] + parts["likelihood_backward"],
        "prior_optimizer": parts["prior_forward"] + parts["optimizer"],
    }
    return {"per_step_ms": parts, "grouped_per_step_ms": grouped, "segments_ms": seg}


def network_forward(batch, device, repeats):
    try:
        from nbf.model import NBFNet, NetConfig
    except ImportError as exc:
        return {"skipped": f"nbf.model not importable ({exc})"}
    out = {}
    for depth in (18, 50):
        net = NBFNet(NetConfig(backbone_depth=depth, feature_dim=DIM)).to(device).eval()
        x = torch.randn(batch, 3, CROP, CROP, device=device)
        times = []
        with torch.no_grad():
            for i in range(repeats + 2):
                sync(device)
                t0 = time.perf_counter()
                net(x)
                sync(device)
                if i >= 2:
                    times.append(time.perf_counter() - t0)
        out[f"resnet{depth}"] = _stats(times)
    return out


def _row(label, stats):
    print(f"{label:44s} {stats['median_s'] * 1e3:9.1f} ms  {stats['images_per_s']:8.1f} img/s",
          flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, default=None, help="default 32 on CUDA, 2 on the CPU")
    ap.add_argument("--repeats", type=int, default=None, help="default 5 on CUDA, 1 on the CPU")
    ap.add_argument("--num-kernels", type=int, default=858)
    ap.add_argument("--dim", type=int, default=DIM)
    ap.add_argument("--size", type=int, default=SIZE, help="feature map side (80: a 320 crop)")
    ap.add_argument("--compile", action="store_true",
                    help="time FitConfig(compile=True) beside the plain step (graph on CUDA), "
                         "one and two hypotheses, and nothing else; the warm-up call's time, "
                         "compilation included, is recorded as compile_call_s")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (default: torch's)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    batch = args.batch or (32 if device.type == "cuda" else 2)
    repeats = args.repeats or (5 if device.type == "cuda" else 1)
    nbv, bank, bg, feats, K, init = scene(batch, device, args.num_kernels, args.dim, args.size)
    result = {"meta": _meta.run_info(device), "batch": batch, "steps": FitConfig().num_steps,
              "num_kernels": nbv.num_kernels, "dim": args.dim, "size": args.size, "fits": {}}
    out = args.out or f"bench/results/fit_{device.type}.json"

    def row(label, stats):  # written after every row: a run stopped at its limit keeps them
        result["fits"][label] = stats
        _row(label, stats)
        _meta.write_json(out, result, indent=1)

    modes = (True, False) if device.type == "cuda" else (False,)
    for two in (False, True):
        for graph in modes[:1] if args.compile else modes:
            label = f"{'two' if two else 'one'}_hypothesis_{'graph' if graph else 'eager'}"
            fitter = Fitter(nbv, bank, bg, FitConfig(two_hypotheses=two, cuda_graph=graph,
                                                     bank_depth=False))
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats()
            stats, _ = time_fit(fitter, feats, K, init, repeats, device)
            stats["images_per_s"] = batch / stats["median_s"]
            if device.type == "cuda":
                stats["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
            row(label, stats)

    def compiled_row(label, cfg):
        """Time a compiled fitter: the first call (compiling) and then the steady calls."""
        fitter = Fitter(nbv, bank, bg, cfg)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        sync(device)
        t0 = time.perf_counter()
        fitter.fit(feats, K, **init)  # compiles, then (CUDA) captures
        sync(device)
        first = time.perf_counter() - t0
        stats, _ = time_fit(fitter, feats, K, init, repeats, device)
        stats["images_per_s"] = batch / stats["median_s"]
        stats["compile_call_s"] = first
        if device.type == "cuda":
            stats["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
        row(label, stats)

    graph = "graph" if modes[0] else "eager"
    for two in (False, True) if args.compile else ():
        compiled_row(f"{'two' if two else 'one'}_hypothesis_{graph}_compiled",
                     FitConfig(two_hypotheses=two, cuda_graph=modes[0], compile=True,
                               bank_depth=False))
    for two in () if args.compile else (False, True):
        key = f"breakdown_{'two' if two else 'one'}_hypothesis_eager"
        result[key] = breakdown(nbv, bank, bg, feats, K, init, device, two)
        print(key, json.dumps({k: round(v, 3) for k, v in result[key]["per_step_ms"].items()}))
    result["network_forward"] = network_forward(batch, device, repeats)
    net = result["network_forward"]
    if "resnet18" in net:
        plain = "one_hypothesis_graph" if device.type == "cuda" else "one_hypothesis_eager"
        for depth in ("resnet18", "resnet50"):
            # the plain step, and (with --compile) the compiled one, of the default config
            for suffix, fit in (("", plain), ("_compiled", plain + "_compiled")):
                if "median_s" not in result["fits"].get(fit, {}):
                    continue
                t = net[depth]["median_s"] + result["fits"][fit]["median_s"]
                result[f"full_inference_one_hypothesis_{depth}{suffix}_images_per_s"] = batch / t
        ms = {k: round(v["median_s"] * 1e3, 2) for k, v in net.items()}
        print("network forward ms", json.dumps(ms))
    _meta.write_json(out, result, indent=1)
    print("wrote", out)


if __name__ == "__main__":
    sys.exit(main())
