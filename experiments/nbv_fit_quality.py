"""How well the Neural Body Volume fits the mesh: silhouette IoU and kernel correspondence at
the 80 x 80 feature map, on synthetic people at their ground-truth pose
(``nbf.nbv.quality.fit_quality``), for the defaults, the previous defaults, the release's
A = 4000·I and a grid of settings.

    python experiments/nbv_fit_quality.py --population template --num 32 --seed 1 \
        --out experiments/results/nbv_fit_quality.json [--grid full] [--device cuda]

The settings were chosen on seed 100; report on another seed (default 1). ``--population``
takes any population of ``SynthConfig`` (``template``, ``train``, ``test``:
the NBV is then the template posed with the sample's pose and β, and the surface map names
template vertices through the population's vertex map).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nbf.body import load_template
from nbf.data import SynthConfig, SynthPeople
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.quality import fit_quality
from nbf.nbv import volume as V
from nbf.nbv.volume import RenderSettings

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402

# name → (from_body_model kwargs, render settings)
NAMED = {
    "default": ({}, {}),
    "default kernels, cutoff 4.6 (smoother)": ({}, dict(cutoff=4.605)),
    "default kernels, cutoff 3.5": ({}, dict(cutoff=3.5)),
    "before (spacing 0.5, round, on the surface, cutoff 4.6)":
        (dict(spacing_scale=0.5, flatten=1.0, inset=0.0), dict(cutoff=4.605)),
    "release A = 4000 I, cutoff 4.6": (dict(precision="constant"), dict(cutoff=4.605)),
    "release A = 4000 I, default cutoff": (dict(precision="constant"), {}),
}
GRIDS = {
    "small": dict(flatten=(1.0, 3.0), spacing_scale=(0.35, 0.4, 0.5), inset=(0.0, 1.0),
                  cutoff=(2.5,)),
    "full": dict(flatten=(1.0, 2.0, 3.0, 4.0), spacing_scale=(0.35, 0.4, 0.45, 0.5),
                 inset=(0.0, 1.0, 1.5), cutoff=(2.0, 2.5, 4.605)),
}


def load_samples(population: str, num: int, seed: int, device: str) -> dict:
    # the population's own people (a body_model argument would render the template instead)
    synth = SynthPeople(SynthConfig(num_samples=num, seed=seed, population=population))
    rs = [synth.render(i) for i in range(num)]
    return {k: torch.from_numpy(np.stack([r[k] for r in rs])).to(device)
            for k in ("pose", "betas", "transl", "K", "surface_map")}


def measure(bm, samples: dict, device: str, model: dict, render: dict) -> dict:
    nbv = NeuralBodyVolume.from_body_model(bm, render_settings=RenderSettings(**render),
                                           **model).to(device)
    start = time.perf_counter()
    q = fit_quality(nbv, samples["pose"], samples["betas"], samples["transl"], samples["K"],
                    samples["surface_map"])
    row = dict(model=model, render=dataclasses.asdict(nbv.render_settings), **q.as_dict())
    row["per_sample_iou_min"] = min(row.pop("per_sample_iou"))
    row["seconds"] = round(time.perf_counter() - start, 2)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--population", default="template")
    ap.add_argument("--num", type=int, default=32)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--grid", choices=sorted(GRIDS) + ["none"], default="small")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="experiments/results/nbv_fit_quality.json")
    args = ap.parse_args()
    torch.manual_seed(0)
    bm = load_template()
    samples = load_samples(args.population, args.num, args.seed, args.device)
    named = {name: measure(bm, samples, args.device, *cfg) for name, cfg in NAMED.items()}
    grid = []
    if args.grid != "none":
        g = GRIDS[args.grid]
        for f, s, i, c in itertools.product(g["flatten"], g["spacing_scale"], g["inset"],
                                            g["cutoff"]):
            grid.append(measure(bm, samples, args.device,
                                dict(flatten=f, spacing_scale=s, inset=i), dict(cutoff=c)))
    result = dict(
        what="NBV fit to the mesh at the 80x80 feature map, ground-truth pose (fit_quality)",
        population=args.population, num_samples=args.num, seed=args.seed,
        device=_meta.device_name(args.device),
        torch=torch.__version__, commit=_meta.git_commit(),
        chosen=dict(spacing_scale=V.DEFAULT_SPACING_SCALE, flatten=V.DEFAULT_FLATTEN,
                    inset=V.DEFAULT_INSET, render=dataclasses.asdict(RenderSettings()),
                    foreground="weights.sum(-1) > 0.5", chosen_on="seed 100, 32 samples"),
        named=named, grid=grid)
    _meta.write_json(args.out, result, indent=1)
    keys = ("iou", "coverage", "hard_iou", "front_ring", "heaviest_exact", "heaviest_ring",
            "heaviest_ring_uniform", "heaviest_ring_mixed", "background_weight_share")
    print(f"{'setting':58s} " + " ".join(f"{k[:12]:>12s}" for k in keys))
    for name, row in list(named.items()) + [(f"{r['model']} cutoff {r['render']['cutoff']}", r)
                                            for r in grid]:
        print(f"{name[:58]:58s} " + " ".join(f"{row[k]:12.3f}" for k in keys))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
