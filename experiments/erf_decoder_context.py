"""Which change to the U-Net + global-context network widens its ERF past 160 px? At init, CPU.

The shipped network's effective receptive field (``erf.py``: the radius holding 90 % of a
feature pixel's input-gradient energy, 320-px crop) is 78 px trained and about 85 px at
initialisation, and its two transformer blocks over the 10 × 10 bottleneck do not widen it.
This driver measures, with ``erf.py``'s method (BN statistics calibrated on 16 training
images, body pixels of clean test people of seed 1000, Hutchinson probes), randomly
initialised variants of the shipped architecture (seed 0 for every one, so the shared parts
start from the same weights):

* ``base``: the shipped architecture.
* ``attend``: ``NetConfig.decoder_context`` (each decoder stage cross-attends to the context
  tokens), its output projections at PyTorch's default init instead of zero (at zero it is
  ``base`` exactly).
* ``attend_sharp``: ``attend`` with the decoder attention's queries scaled by 30 (each pixel
  reads a few cells, as a trained network's attention may; ``erf_sharp_attention.py`` did the
  same to the bottleneck's blocks).
* ``add``: the tokens projected (1 × 1) to each decoder stage's width, bilinearly upsampled and
  added to its output (no attention in the decoder).
* ``noskip4``: the stride-4 skip replaced by zeros (its gradient path cut; the parameters that
  read it are left in place, so the parameter count is the shipped one's).
* ``gate4_8``: the stride-4 and stride-8 skips multiplied by 0.25.
* ``attend_noskip4``: ``attend`` and ``noskip4`` together.
* ``attend_sharp_out3``: ``attend_sharp`` with the output projections ×3 (a branch training
  has grown).
* ``attend_sharp_gate4_8``: ``attend_sharp`` and ``gate4_8`` together.

For each it also counts parameters, the bf16 file size (the shipped file's plus two bytes per
added parameter) and times the CPU forward (batch 1 and 4, eval, no gradient, median of 3 after
a warm-up, this machine's threads).

    PYTHONPATH=python:. python experiments/erf_decoder_context.py \
        --out experiments/results/erf_decoder_context_cpu.json [--only base,attend]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import erf as E
from nbf.body import load_template
from nbf.data.pipeline import PipelineConfig
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.model import NBFNet
from nbf.model.net import PRETRAINED_PATH, read_pretrained
from nbf.model.unet import UNet
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.labels import feature_labels
from nbf.train.config import load_config

SHIPPED_FILE_MB = PRETRAINED_PATH.stat().st_size / 1e6
VARIANTS = ("base", "attend", "attend_sharp", "add", "noskip4", "gate4_8", "attend_noskip4",
            "attend_sharp_out3", "attend_sharp_gate4_8")
SHARP = 30.0


def variant_forward(skip_scale: dict, add: nn.ModuleList | None):
    """A UNet.forward whose skips at stride s are multiplied by skip_scale[s] (default 1) and,
    with ``add``, the upsampled projected tokens added to each decoder stage's output."""
    def forward(self, image):
        skips, tokens = self.encode(image)
        x = skips[-1]
        grid = x.shape[-2:]
        outs = []
        for i, (stage, skip) in enumerate(zip(self.decoder, reversed(skips[:-1]))):
            stride = image.shape[-1] // skip.shape[-1]
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = stage(torch.cat([x, skip * skip_scale.get(stride, 1.0)], dim=1))
            if self.attend is not None:
                x = self.attend[i](x, tokens, grid)
            if add is not None:
                g = add[i](tokens).transpose(1, 2).reshape(x.shape[0], -1, *grid)
                x = x + F.interpolate(g, size=x.shape[-2:], mode="bilinear",
                                      align_corners=False)
            outs.append(x)
        feats = F.normalize(self.head(x).float(), dim=1)
        from nbf.model.unet import UNetOutput
        return UNetOutput(features=feats, decoder=tuple(outs), bottleneck=skips[-1])
    return forward


def sharpen(module):
    """Scale a DecoderContext's queries by SHARP (its q projection's weight and bias, and the
    position projection)."""
    with torch.no_grad():
        module.q.weight.mul_(SHARP)
        module.q.bias.mul_(SHARP)
        module.pos.weight.mul_(SHARP)


def build(name: str, cfg):
    torch.manual_seed(0)
    attend = name.startswith("attend")
    net = NBFNet(dataclasses.replace(cfg, backbone_weights=None, decoder_context=attend))
    if attend:  # default init of the output projections (zero would make it ``base``)
        torch.manual_seed(1)
        for m in net.unet.attend:
            m.out.reset_parameters()
            if name.startswith("attend_sharp"):
                sharpen(m)
            if name == "attend_sharp_out3":
                with torch.no_grad():
                    m.out.weight.mul_(3.0)
    skip_scale = {"noskip4": {4: 0.0}, "attend_noskip4": {4: 0.0},
                  "gate4_8": {4: 0.25, 8: 0.25},
                  "attend_sharp_gate4_8": {4: 0.25, 8: 0.25}}.get(name, {})
    add = None
    if name == "add":
        torch.manual_seed(1)
        add = nn.ModuleList(nn.Linear(cfg.context_dim, c) for c in net.unet.decoder_channels)
        net.unet.add_tokens = add  # counted and calibrated with the network
    net.unet.forward = variant_forward(skip_scale, add).__get__(net.unet, UNet)
    return net


def forward_ms(net, batch: int, repeats: int = 3, clock=time.perf_counter) -> float:
    x = torch.randn(batch, 3, E.CROP, E.CROP)
    net.eval()
    with torch.no_grad():
        net(x)
        t = []
        for _ in range(repeats):
            t0 = clock()
            net(x)
            t.append(clock() - t0)
    return 1000 * float(np.median(t))


def timing(args, names) -> None:
    """CPU forward times of ``names``, interleaved so that a busy machine slows all alike."""
    cfg = load_config(args.config).model
    nets = {n: build(n, cfg).eval() for n in names}
    times = {n: {"1": [], "4": []} for n in names}
    cpu = {n: {"1": [], "4": []} for n in names}
    for _ in range(args.rounds):
        for n, net in nets.items():
            for b in (1, 4):
                times[n][str(b)].append(forward_ms(net, b))
    # the CPU time of one thread: what a shared machine's load disturbs least
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    for _ in range(args.rounds):
        for n, net in nets.items():
            for b in (1, 4):
                cpu[n][str(b)].append(forward_ms(net, b, clock=time.process_time))
    torch.set_num_threads(threads)
    out = Path(args.out)
    report = json.loads(out.read_text()) if out.is_file() else {}
    report["timing"] = {"threads": torch.get_num_threads(), "rounds": args.rounds,
                        "note": "median of rounds, each the median of 3 forwards after a "
                        "warm-up; eval, no gradient, 320-px crops, float32",
                        "forward_ms": {n: {b: float(np.median(v)) for b, v in t.items()}
                                       for n, t in times.items()},
                        "all_ms": times,
                        "one_thread_cpu_ms": {n: {b: float(np.median(v)) for b, v in t.items()}
                                              for n, t in cpu.items()}}
    out.write_text(json.dumps(report, indent=1) + "\n")
    for n, t in report["timing"]["forward_ms"].items():
        c = report["timing"]["one_thread_cpu_ms"][n]
        print(f"{n:<22} batch 1 {t['1']:7.1f} ms, batch 4 {t['4']:7.1f} ms (wall); one "
              f"thread's CPU time {c['1']:7.1f}, {c['4']:7.1f} ms")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--only", default="", help=f"comma-separated subset of {VARIANTS}")
    p.add_argument("--images", type=int, default=4)
    p.add_argument("--pixels", type=int, default=4)
    p.add_argument("--probes", type=int, default=2)
    p.add_argument("--calib", type=int, default=16)
    p.add_argument("--config", default="python/nbf/model/assets/nbf_net_context_train.toml")
    p.add_argument("--no-timing", action="store_true")
    p.add_argument("--timing-only", action="store_true", help="only the CPU forward times, "
                   "the variants interleaved over --rounds rounds (medians kept)")
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    warnings.filterwarnings("ignore", category=RuntimeWarning)
    names = [x for x in args.only.split(",") if x] or list(VARIANTS)
    if args.timing_only:
        return timing(args, names)
    nbv = NeuralBodyVolume.from_settings(load_template(), read_pretrained()["nbv"])
    clean = PipelineConfig(crop_size=E.CROP)
    test = SynthPeople(SynthConfig(num_samples=args.images, seed=1000, population="test",
                                   occluder_prob=0.0, crop_size=E.CROP, pipeline=clean))
    calib = SynthPeople(SynthConfig(num_samples=args.calib, seed=77, population="train",
                                    crop_size=E.CROP, pipeline=clean))
    calib_images = torch.stack([calib[i]["image"] for i in range(args.calib)]).float()
    gen = np.random.default_rng(1000)
    samples = []
    for i in range(args.images):  # the pixels erf.py draws
        s = test[i]
        lab = feature_labels(nbv, s["surface_map"][None], s["occlusion_mask"][None],
                             s["smpl_joints3d"][None, :, :3].float())
        body = torch.nonzero((lab.kernel_map[0] >= 0) & ~lab.occluded_map[0]).numpy()
        pick = body[gen.choice(len(body), size=min(args.pixels, len(body)), replace=False)]
        samples.append((s["image"].float(), [tuple(x) for x in pick]))
    cfg = load_config(args.config).model
    out = Path(args.out)
    report = json.loads(out.read_text()) if out.is_file() else {}
    report.update({"crop": E.CROP, "images": args.images, "pixels_per_image": args.pixels,
                   "probes": args.probes, "seed": 1000, "commit": E.git_commit(),
                   "torch": torch.__version__, "device": "cpu", "threads":
                   torch.get_num_threads(), "cpu_count": os.cpu_count(),
                   "cpu": platform.processor() or platform.machine()})
    report.setdefault("variants", {})
    base_params = sum(q.numel() for q in NBFNet(cfg).parameters())
    for name in names:
        net = build(name, cfg)
        E.calibrate_batchnorm(net, calib_images)
        t0 = time.perf_counter()
        g = torch.Generator().manual_seed(1000)
        rows = []
        for image, pixels in samples:
            rows += E.erf_of(net, image, pixels, args.probes, g)
        params = sum(q.numel() for q in net.parameters())
        rec = {"summary": E.summary(rows), "pixels": rows, "parameters": params,
               "file_mb_bf16": SHIPPED_FILE_MB + 2 * (params - base_params) / 1e6,
               "erf_seconds": time.perf_counter() - t0}
        if not args.no_timing:
            rec["forward_ms"] = {str(b): forward_ms(net, b) for b in (1, 4)}
        report["variants"][name] = rec
        s = rec["summary"]["r90"]
        print(f"{name:<16} r90 median {s['median']:6.1f} (min {s['min']:.1f}, max "
              f"{s['max']:.1f}) px; {params / 1e6:.2f} M, {rec['file_mb_bf16']:.1f} MB; "
              f"forward {rec.get('forward_ms')}", flush=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
