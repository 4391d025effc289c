"""Renderer benchmark: compiled kernels against the pure-PyTorch reference.

    python bench/bench_render.py --device cpu            # W-fit (B=2) and W-scale on the CPU
    python bench/bench_render.py --device cuda           # W-fit (B=32, D=128/64), W-train, W-scale, W-dense, overhead
    python bench/bench_render.py --device cuda --peers gsplat --no-reference   # gsplat too, same inputs

Prints a table and writes JSON (device, torch, commit, median / quartiles / min over repeats,
peak memory) to bench/results/render_<device>.json. Timings on CUDA use events after warm-up;
on the CPU, perf_counter. Inputs are rotated among several sets so repeated runs do not
measure one cached buffer.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
from dataclasses import dataclass, field

import torch

import nbf_ext

import _meta
import _timing

# ---------------------------------------------------------------------------- workloads

# A 1.7 m stick-figure body: (start, end, radius) capsules in metres, y down, feet at +0.85.
_BODY = [
    ((0.0, -0.25, 0.0), (0.0, 0.05, 0.0), 0.14),  # torso
    ((0.0, -0.55, 0.0), (0.0, -0.40, 0.0), 0.10),  # head
    ((-0.18, -0.25, 0.0), (-0.45, -0.05, 0.0), 0.05),  # arms
    ((-0.45, -0.05, 0.0), (-0.62, 0.15, 0.0), 0.04),
    ((0.18, -0.25, 0.0), (0.45, -0.05, 0.0), 0.05),
    ((0.45, -0.05, 0.0), (0.62, 0.15, 0.0), 0.04),
    ((-0.09, 0.08, 0.0), (-0.12, 0.45, 0.0), 0.07),  # legs
    ((-0.12, 0.45, 0.0), (-0.13, 0.85, 0.0), 0.05),
    ((0.09, 0.08, 0.0), (0.12, 0.45, 0.0), 0.07),
    ((0.12, 0.45, 0.0), (0.13, 0.85, 0.0), 0.05),
]


def body_kernels(n: int, gen: torch.Generator) -> torch.Tensor:
    """n points on the surfaces of the capsules, in proportion to their areas. [n, 3]"""
    segs = torch.tensor([[*a, *b, r] for a, b, r in _BODY])
    length = (segs[:, 3:6] - segs[:, :3]).norm(dim=1)
    area = 2 * math.pi * segs[:, 6] * length
    which = torch.multinomial(area / area.sum(), n, replacement=True, generator=gen)
    s = segs[which]
    t = torch.rand(n, 1, generator=gen)
    axis = s[:, 3:6] - s[:, :3]
    centre = s[:, :3] + t * axis
    u = torch.randn(n, 3, generator=gen)
    axis_n = axis / axis.norm(dim=1, keepdim=True)
    u = u - (u * axis_n).sum(1, keepdim=True) * axis_n
    return centre + s[:, 6:7] * u / u.norm(dim=1, keepdim=True)


@dataclass
class Workload:
    name: str
    b: int
    n: int
    size: int
    k: int
    d: int
    grads: tuple = ("means",)
    splat: bool = False
    note: str = ""
    inputs: list = field(default_factory=list)


def make_inputs(w: Workload, device, seed: int):
    gen = torch.Generator().manual_seed(seed)
    if w.name == "overhead":
        # A scene too small to keep the GPU busy: its eager time is the fixed cost of a call
        # (Python, autograd, launches), its graph time that of the kernels' launches alone.
        means = torch.randn(w.b, w.n, 3, generator=gen) * 0.2 + torch.tensor([0.0, 0.0, 5.0])
        prec = 100.0 * torch.eye(3).expand(w.b, w.n, 3, 3)
        intr = torch.tensor([[40.0, 40.0, w.size / 2, w.size / 2]]).repeat(w.b, 1)
    elif w.name == "W-dense":
        # 1e5 isotropic kernels of 2.5 px filling a 512 x 512 view at 3-6 m (f = 600): ~10 tiles
        # a kernel, ~340 candidates a pixel.
        f = 600.0
        z = 3 + 3 * torch.rand(w.b, w.n, 1, generator=gen)
        xy = (torch.rand(w.b, w.n, 2, generator=gen) - 0.5) * (w.size / f) * z
        sig = (2.5 * z / f)[..., None]
        means = torch.cat([xy, z], -1)
        prec = torch.eye(3).expand(w.b, w.n, 3, 3) / (2 * sig**2)
        intr = torch.tensor([[f, f, w.size / 2, w.size / 2]]).repeat(w.b, 1)
    elif w.name.startswith("W-scale"):
        z = 2 + 8 * torch.rand(w.b, w.n, 1, generator=gen)
        xy = (torch.rand(w.b, w.n, 2, generator=gen) * 2 - 1) * 0.5 * z
        means = torch.cat([xy, z], -1)
        sig = 0.004 + 0.02 * torch.rand(w.b, w.n, 1, 1, generator=gen)
        prec = torch.eye(3).expand(w.b, w.n, 3, 3) / (2 * sig**2)
        f = float(w.size)
        intr = torch.tensor([[f, f, w.size / 2, w.size / 2]]).repeat(w.b, 1)
    else:
        # 3DNBF fitting scene: A = 4000 I, a 1.7 m body 35 m away, f = 1250, c = (40, 40).
        means = torch.stack([body_kernels(w.n, gen) for _ in range(w.b)])
        yaw = torch.rand(w.b, generator=gen) * 2 * math.pi
        c, s = torch.cos(yaw), torch.sin(yaw)
        rot = torch.zeros(w.b, 3, 3)
        rot[:, 0, 0], rot[:, 0, 2], rot[:, 1, 1], rot[:, 2, 0], rot[:, 2, 2] = c, s, 1, -s, c
        means = means @ rot.transpose(1, 2) + torch.tensor([0.0, 0.0, 35.0])
        prec = 4000.0 * torch.eye(3).expand(w.b, w.n, 3, 3)
        intr = torch.tensor([[1250.0, 1250.0, 40.0, 40.0]]).repeat(w.b, 1)
    feats = torch.nn.functional.normalize(torch.randn(w.n, w.d, generator=gen), dim=1)
    cot = torch.randn(w.b, w.size, w.size, w.d, generator=gen)
    to = lambda t: t.to(device).contiguous()  # noqa: E731
    return dict(means=to(means), precisions=to(prec), features=to(feats), intrinsics=to(intr), cot=to(cot))


# ---------------------------------------------------------------------------- timing


class Timer:
    def __init__(self, device):
        self.cuda = device.type == "cuda"

    def __call__(self, fn, repeats, warmup):
        return _timing.time_ms(fn, self.cuda, repeats, warmup)


def run_case(fn_render, w: Workload, inputs, timer, repeats, warmup, device):
    sets = inputs
    state = {"i": 0}

    def pick():
        state["i"] = (state["i"] + 1) % len(sets)
        return sets[state["i"]]

    def forward(requires_grad=False):
        x = pick()
        m = x["means"].requires_grad_(requires_grad and "means" in w.grads)
        out = fn_render(m, x["precisions"], x["features"], x["intrinsics"], (w.size, w.size), w.k)
        if w.splat:
            nbf_ext.splat(out.indices, out.weights, x["cot"], w.n)
        return out, x, m

    def fwd():
        with torch.no_grad():
            forward()

    def fwd_bwd():
        # The cotangent goes straight into backward: no loss kernels (a product and a sum over
        # the whole feature image) are timed, only the renderer.
        out, x, m = forward(True)
        torch.autograd.backward(out.features, x["cot"])
        m.grad = None

    results = {}
    for label, fn in (("forward", fwd), ("forward_backward", fwd_bwd)):
        if label == "forward_backward" and w.splat:
            continue
        if device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        results[label] = timer(fn, repeats, warmup)
        if device.type == "cuda":
            results[label]["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
    if device.type == "cuda" and fn_render is nbf_ext.render:
        # The same passes captured in a CUDA graph and replayed: the GPU's time without the
        # Python/launch overhead (a fitting loop can be captured this way).
        for label, fn in (("graph_forward", fwd), ("graph_forward_backward", fwd_bwd)):
            if label == "graph_forward_backward" and w.splat:
                continue
            results[label] = timer(_timing.capture(fn)[0], repeats, warmup)
    if "forward_backward" in results:
        # Backward alone: the difference of medians (autograd cannot run it without a forward).
        # Omitted when noise makes it meaningless (the reference's forward alone can time slower).
        est = results["forward_backward"]["median_ms"] - results["forward"]["median_ms"]
        if est > 0:
            results["backward_est"] = {"median_ms": est}
    return results


_GSPLAT_INPUTS = {}


def gsplat_render(means, precisions, features, intrinsics, size, k):
    """The same scene through gsplat's 3D Gaussian rasterizer (gsplat.rasterization): density
    exp(-(x-mu)^T A (x-mu)) is a Gaussian of covariance A^-1 / 2, here isotropic (scale
    sigma = (2 A_xx)^-1/2, identity rotation), opacity 1, colours = the features, identity
    camera pose, the same intrinsics; one camera per image. gsplat alpha-composites (no K).
    The derived inputs are made once per input set (cached), not timed."""
    import gsplat

    b, n = means.shape[:2]
    key = (precisions.data_ptr(), features.data_ptr(), intrinsics.data_ptr())
    if key not in _GSPLAT_INPUTS:
        scales = (2 * precisions[..., 0, 0]).rsqrt()[..., None].expand(b, n, 3).contiguous()
        quats = means.new_tensor([1.0, 0.0, 0.0, 0.0]).expand(b, n, 4).contiguous()
        ks = torch.zeros(b, 1, 3, 3, device=means.device)
        ks[:, 0, 0, 0], ks[:, 0, 1, 1] = intrinsics[:, 0], intrinsics[:, 1]
        ks[:, 0, 0, 2], ks[:, 0, 1, 2], ks[:, 0, 2, 2] = intrinsics[:, 2], intrinsics[:, 3], 1.0
        view = torch.eye(4, device=means.device).expand(b, 1, 4, 4).contiguous()
        feats = (features if features.dim() == 3 else features.expand(b, n, features.shape[-1])).contiguous()
        _GSPLAT_INPUTS[key] = (quats, scales, means.new_ones(b, n), feats, view, ks)
    quats, scales, opacities, feats, view, ks = _GSPLAT_INPUTS[key]
    colors, _, _ = gsplat.rasterization(means, quats, scales, opacities, feats, view, ks, size[1], size[0])

    class Out:  # the field run_case reads
        pass

    out = Out()
    out.features = colors[:, 0]  # [B, H, W, D]
    return out


def check_isotropic(inputs):
    for x in inputs:
        p = x["precisions"]
        iso = p[..., 0, 0, None, None] * torch.eye(3, device=p.device)
        if not torch.allclose(p, iso):
            raise ValueError("the gsplat mapping here takes isotropic kernels only")


def metadata(device):
    return {**_meta.run_info(device), "module": os.environ.get("NBF_EXT_LIBRARY") or "nbf_ext._C"}


def workloads(device, quick):
    if device.type == "cuda":
        ws = [
            Workload("W-fit D=128", 32, 858, 80, 10, 128),
            Workload("W-fit D=64", 32, 858, 80, 10, 64),
            Workload("W-train", 64, 858, 80, 1, 128, grads=(), splat=True, note="render + splat, no grad"),
            Workload("W-scale", 4, 100_000, 512, 16, 32),
            Workload("W-dense", 4, 100_000, 512, 16, 32, note="the W-scale target's scene: 2.5 px kernels at 3-6 m"),
            Workload("overhead", 1, 16, 16, 1, 4, note="fixed cost of a call: 16 kernels, 16x16"),
        ]
    else:
        ws = [Workload("W-fit D=64", 2, 858, 80, 10, 64), Workload("W-scale", 1 if quick else 2, 100_000, 256, 16, 32)]
    return ws


def write_report(report, path, device):
    """Written after every workload, so a run cut short keeps what it measured."""
    report["meta"]["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = path or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"render_{device.type}.json")
    return _meta.write_json(out, report)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--repeats", type=int, default=None, help="repeats of the extension (default 100 CUDA, 20 CPU)")
    ap.add_argument("--ref-repeats", type=int, default=None, help="repeats of the reference (default 10 CUDA, 3 CPU)")
    ap.add_argument("--reference-scale", choices=["auto", "yes", "no"], default="auto",
                    help="time the reference at W-scale too (auto: no; it takes minutes a call)")
    ap.add_argument("--quick", action="store_true", help="smaller CPU W-scale batch")
    ap.add_argument("--no-reference", action="store_true", help="time the extension only")
    ap.add_argument("--out", default=None, help="JSON path (default bench/results/render_<device>.json)")
    ap.add_argument("--only", default=None, help="comma-separated workload names (e.g. 'W-fit D=128,overhead')")
    ap.add_argument("--peers", default="", help="comma-separated peers to time on the same inputs: gsplat")
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if not nbf_ext.has_extension():
        sys.exit("the compiled extension is not built: pip install --no-build-isolation .")
    timer = Timer(device)
    cuda = device.type == "cuda"
    reps = args.repeats or (100 if cuda else 20)
    ref_reps = args.ref_repeats or (10 if cuda else 3)
    report = {"meta": metadata(device), "workloads": []}
    rows = []
    chosen = workloads(device, args.quick)
    if args.only:
        names = [x.strip() for x in args.only.split(",")]
        unknown = [x for x in names if x not in {w.name for w in chosen}]
        if unknown:
            sys.exit(f"unknown workload(s) {unknown}; choose from {[w.name for w in chosen]}")
        chosen = [w for w in chosen if w.name in names]
    for w in chosen:
        inputs = [make_inputs(w, device, seed) for seed in range(3 if w.n < 10_000 else 1)]
        entry = {"name": w.name, "B": w.b, "N": w.n, "H": w.size, "W": w.size, "K": w.k, "D": w.d,
                 "grads": list(w.grads), "note": w.note}
        entry["extension"] = run_case(nbf_ext.render, w, inputs, timer, reps, 5, device)
        scale = w.name.startswith("W-scale")
        if args.no_reference:
            entry["reference"] = "skipped (--no-reference)"
        elif not scale:
            entry["reference"] = run_case(nbf_ext.render_reference, w, inputs, timer, ref_reps, 1, device)
        elif args.reference_scale == "yes":
            entry["reference"] = run_case(nbf_ext.render_reference, w, inputs, timer, 1, 0, device)
        else:
            entry["reference"] = "skipped (--reference-scale yes to time it)"
        if "gsplat" in args.peers.split(",") and cuda and w.name.startswith(("W-fit", "W-scale", "W-dense")):
            try:
                check_isotropic(inputs)
                entry["gsplat"] = run_case(gsplat_render, w, inputs, timer, reps, 5, device)
            except Exception as exc:  # a peer that does not run is reported, not fatal
                entry["gsplat"] = f"failed: {type(exc).__name__}: {exc}"[:500]
            g = entry["gsplat"]
            for label in ("forward", "forward_backward"):
                if isinstance(g, dict) and label in g:
                    rows.append((w.name, "gsplat " + label, g[label]["median_ms"], None, None))
        report["workloads"].append(entry)
        for label in ("forward", "forward_backward", "graph_forward", "graph_forward_backward"):
            if label not in entry["extension"]:
                continue
            ext = entry["extension"][label]["median_ms"]
            ref_entry = entry["reference"] if isinstance(entry["reference"], dict) else {}
            ref = ref_entry.get(label, {}).get("median_ms")
            rows.append((w.name, label, ext, ref, ref / ext if ref else None))
        print(f"done {w.name}: {json.dumps(entry['extension'])}", file=sys.stderr, flush=True)
        write_report(report, args.out, device)
    out = write_report(report, args.out, device)
    name = report["meta"].get("gpu", report["meta"].get("cpu"))
    print(f"\n{name}, torch {torch.__version__}, commit {report['meta']['commit'][:10]}")
    print(f"{'workload':<14}{'pass':<24}{'extension ms':>14}{'reference ms':>14}{'speed-up':>10}")
    for name, label, ext, ref, sp in rows:
        ref_s = f"{ref:14.3f}" if ref else f"{'-':>14}"
        sp_s = f"{sp:9.0f}x" if sp else f"{'-':>10}"
        print(f"{name:<14}{label:<24}{ext:14.3f}{ref_s}{sp_s}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
