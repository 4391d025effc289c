"""Can the context network's attention path carry the ERF past 160 px? A probe at random init.

At initialisation the attention is nearly uniform and its branch small, so the context stage
adds nothing to the effective receptive field (``erf.py``). This probe makes the randomly
initialised network's attention sharp (queries scaled by ``T``: each cell then attends to a
few others, as a trained network's may) and its branch stronger (its output scaled by
``GAIN``), and measures the ERF of 4 body pixels of 2 test people (seed 1000) as ``erf.py``
does. It says whether the architecture has a path to a large ERF, not whether training takes
it.

    PYTHONPATH=python:. python experiments/erf_sharp_attention.py [--settings 1:1,30:1,30:10]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

import erf as E
from nbf.body import load_template
from nbf.data.pipeline import PipelineConfig
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.model import NBFNet
from nbf.model import context as C
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.labels import feature_labels
from nbf.train.config import NBVSettings, load_config


def scaled_block(T: float, gain: float):
    def forward(self, x):
        B, n, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).reshape(B, n, 3, self.heads, d // self.heads) \
            .permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q * T, k, v)
        x = x + gain * self.proj(a.transpose(1, 2).reshape(B, n, d))
        return x + self.mlp(self.norm2(x))
    return forward


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--settings", default="1:1,30:1,30:10", help="T:GAIN, comma-separated")
    p.add_argument("--config", default="python/nbf/model/assets/nbf_net_context_train.toml")
    p.add_argument("--out", default="experiments/results/erf_sharp_attention_cpu.json")
    args = p.parse_args()
    nbv = NeuralBodyVolume.from_settings(load_template(), dataclasses.asdict(NBVSettings()))
    clean = PipelineConfig(crop_size=E.CROP)
    test = SynthPeople(SynthConfig(num_samples=2, seed=1000, population="test",
                                   occluder_prob=0.0, crop_size=E.CROP, pipeline=clean))
    calib = SynthPeople(SynthConfig(num_samples=4, seed=77, population="train",
                                    crop_size=E.CROP, pipeline=clean))
    calib_images = torch.stack([calib[i]["image"] for i in range(4)]).float()
    rng = np.random.default_rng(0)
    samples = []
    for i in range(2):
        s = test[i]
        lab = feature_labels(nbv, s["surface_map"][None], s["occlusion_mask"][None],
                             s["smpl_joints3d"][None, :, :3].float())
        body = torch.nonzero(lab.kernel_map[0] >= 0).numpy()
        samples.append((s["image"].float(),
                        [tuple(x) for x in body[rng.choice(len(body), 2, replace=False)]]))
    cfg = load_config(args.config).model
    plain = C.Block.forward
    report = {"commit": E.git_commit(), "torch": torch.__version__, "device": "cpu",
              "settings": {}}
    for item in args.settings.split(","):
        T, gain = (float(x) for x in item.split(":"))
        C.Block.forward = scaled_block(T, gain)
        try:
            torch.manual_seed(0)
            net = NBFNet(cfg)
            E.calibrate_batchnorm(net, calib_images, chunk=4)
            rows, gen = [], torch.Generator().manual_seed(0)
            for image, pixels in samples:
                rows += E.erf_of(net, image, pixels, 2, gen)
        finally:
            C.Block.forward = plain
        report["settings"][f"T{T:g}_gain{gain:g}"] = {"T": T, "gain": gain, "pixels": rows}
        print(f"T {T:g}, gain {gain:g}: r90 {[round(r['r90']) for r in rows]} px, "
              f"r50 {[round(r['r50']) for r in rows]} px", flush=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
