"""Effective receptive field of the feature network at the 320-px crop.

For a feature pixel p, the input-gradient energy at crop pixel x is Σ_d Σ_c (∂f_d(p)/∂I_c(x))²
(f the unit feature vector, I the normalised image); the ERF radius is the smallest radius
around p's centre in the crop that holds 90 % of that energy (and, for the shape, 50 %). The
sum over the D feature channels is estimated with Hutchinson probes: for u ~ N(0, I_D),
E[(uᵀ ∂f/∂I)²] = Σ_d (∂f_d/∂I)², so one backward pass through a batch of copies of the image
(one probe each) gives the energy of every probe at once. Networks run in eval mode, so the
copies do not interact.

A randomly initialised network has BatchNorm statistics of 0 and 1, which do not describe its
activations; its running statistics are first set to their averages over ``--calib`` training
images (forward passes in train mode, no gradient), which is the network that step 1 of a run
trains.

Feature pixels: ``--pixels`` random visible body pixels (ground-truth labels) of each of
``--images`` clean test people (seed ``--seed``).

    PYTHONPATH=python:. python experiments/erf.py --out experiments/results/erf_cpu.json \
        [--images 4] [--pixels 4] [--probes 4] [--config python/nbf/model/assets/X.toml]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from nbf.body import load_template
from nbf.data.pipeline import PipelineConfig
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.model import NBFNet, NetConfig, load_pretrained
from nbf.model.net import PRETRAINED_PATH, read_pretrained
from nbf.model.unet import OUTPUT_STRIDE
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.labels import feature_labels
from nbf.train.config import load_config

CROP = 320
SHARES = (0.5, 0.9)


def calibrate_batchnorm(net: NBFNet, images: torch.Tensor, chunk: int = 4) -> None:
    """Running BN statistics := their exact averages over ``images`` [B, 3, H, W]."""
    bns = [m for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    net.train()
    with torch.no_grad():
        for s in range(0, len(images), chunk):
            net(images[s:s + chunk])
    net.eval()


def radii(energy: torch.Tensor, cy: float, cx: float) -> dict:
    """energy [H, W] ≥ 0 → the radius (px) around (cy, cx) holding each share of SHARES."""
    H, W = energy.shape
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                            torch.arange(W, dtype=torch.float64), indexing="ij")
    r = ((yy - cy) ** 2 + (xx - cx) ** 2).sqrt().flatten()
    order = torch.argsort(r)
    cum = torch.cumsum(energy.double().flatten()[order], 0)
    cum = cum / cum[-1]
    out = {}
    for share in SHARES:
        i = int(torch.searchsorted(cum, torch.tensor([share], dtype=torch.float64)))
        out[f"r{int(share * 100)}"] = float(r[order[min(i, len(order) - 1)]])
    return out


def erf_of(net: NBFNet, image: torch.Tensor, pixels, probes: int, gen: torch.Generator) -> list:
    """ERF radii of feature pixels ``pixels`` [(row, col), …] of one image [3, H, W]."""
    D = net.feature_dim
    n = len(pixels) * probes
    x = image[None].repeat(n, 1, 1, 1).requires_grad_(True)
    f = net(x).features  # n x D x h x w
    u = torch.randn(n, D, generator=gen)
    rows = torch.tensor([p[0] for p in pixels for _ in range(probes)])
    cols = torch.tensor([p[1] for p in pixels for _ in range(probes)])
    picked = f[torch.arange(n), :, rows, cols]  # n x D
    (picked * u).sum().backward()
    energy = (x.grad ** 2).sum(1).reshape(len(pixels), probes, *image.shape[-2:]).mean(1)
    out = []
    for (i, j), e in zip(pixels, energy):
        c = OUTPUT_STRIDE * np.array([i, j]) + (OUTPUT_STRIDE - 1) / 2  # the pixel's centre
        out.append({"pixel": [int(i), int(j)], **radii(e, float(c[0]), float(c[1]))})
    return out


def summary(rows: list) -> dict:
    res = {}
    for k in (f"r{int(s * 100)}" for s in SHARES):
        v = np.array([r[k] for r in rows])
        res[k] = {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()),
                  "mean": float(v.mean())}
    return res


def git_commit() -> str:
    try:
        return subprocess.check_output(["git", "rev-parse", "HEAD"], text=True,
                                       stderr=subprocess.DEVNULL).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--images", type=int, default=4)
    p.add_argument("--pixels", type=int, default=4, help="body pixels per image")
    p.add_argument("--probes", type=int, default=4, help="Hutchinson probes per pixel")
    p.add_argument("--seed", type=int, default=1000, help="test draw")
    p.add_argument("--calib", type=int, default=16, help="training images for BN statistics")
    p.add_argument("--config", default="python/nbf/model/assets/nbf_net_context_train.toml",
                   help="training config whose [model] is the new architecture")
    p.add_argument("--weights", default=str(PRETRAINED_PATH), help="the trained network file")
    p.add_argument("--new-weights", default=None, help="a trained file of the new architecture")
    p.add_argument("--only", default="", help="comma-separated networks to measure (default "
                   "all): shipped_trained, shipped_random, new_random, new_random_no_context, "
                   "new_trained (with --new-weights)")
    args = p.parse_args()
    args.only = [x for x in args.only.split(",") if x]
    warnings.filterwarnings("ignore", category=RuntimeWarning)
    torch.manual_seed(0)
    nbv = NeuralBodyVolume.from_settings(load_template(), read_pretrained(args.weights)["nbv"])
    clean = PipelineConfig(crop_size=CROP)
    test = SynthPeople(SynthConfig(num_samples=args.images, seed=args.seed, population="test",
                                   occluder_prob=0.0, crop_size=CROP, pipeline=clean))
    calib = SynthPeople(SynthConfig(num_samples=args.calib, seed=77, population="train",
                                    crop_size=CROP, pipeline=clean))
    calib_images = torch.stack([calib[i]["image"] for i in range(args.calib)]).float()
    gen = np.random.default_rng(args.seed)
    samples = []
    for i in range(args.images):
        s = test[i]
        lab = feature_labels(nbv, s["surface_map"][None], s["occlusion_mask"][None],
                             s["smpl_joints3d"][None, :, :3].float())
        body = torch.nonzero((lab.kernel_map[0] >= 0) & ~lab.occluded_map[0]).numpy()
        pick = body[gen.choice(len(body), size=min(args.pixels, len(body)), replace=False)]
        samples.append((s["image"].float(), [tuple(x) for x in pick]))

    shipped, _ = load_pretrained(args.weights)
    shipped_cfg = shipped.config
    new_cfg = load_config(args.config).model
    nets = {"shipped_trained": shipped}
    # the new network without its context stage: what the attention adds at initialisation
    plain = dataclasses.replace(new_cfg, context_layers=0)
    for name, cfg in (("shipped_random", shipped_cfg), ("new_random", new_cfg),
                      ("new_random_no_context", plain)):
        if args.only and name not in args.only:
            continue
        torch.manual_seed(0)
        nets[name] = NBFNet(dataclasses.replace(cfg, backbone_weights=None))
        calibrate_batchnorm(nets[name], calib_images)
    if args.only:
        nets = {k: v for k, v in nets.items() if k in args.only}
    if args.new_weights:
        nets["new_trained"] = load_pretrained(args.new_weights)[0]
    report = {"crop": CROP, "shares": list(SHARES), "images": args.images,
              "pixels_per_image": args.pixels, "probes": args.probes, "seed": args.seed,
              "commit": git_commit(), "torch": torch.__version__, "device": "cpu",
              "cpu": platform.processor() or platform.machine(), "networks": {}}
    for name, net in nets.items():
        net.eval()
        t0 = time.perf_counter()
        g = torch.Generator().manual_seed(args.seed)
        rows = []
        for image, pixels in samples:
            rows += erf_of(net, image, pixels, args.probes, g)
        cfg = dataclasses.asdict(net.config)
        report["networks"][name] = {"config": cfg, "summary": summary(rows), "pixels": rows,
                                    "parameters": sum(q.numel() for q in net.parameters()),
                                    "seconds": time.perf_counter() - t0}
        s = report["networks"][name]["summary"]
        print(f"{name:<16} r90 median {s['r90']['median']:6.1f} px "
              f"(min {s['r90']['min']:.1f}, max {s['r90']['max']:.1f}); "
              f"r50 median {s['r50']['median']:.1f} px", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
