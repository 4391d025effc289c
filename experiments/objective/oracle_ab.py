"""A/B of fitter and orientation-bin settings on oracle features, started at the truth and at the
network's init: the truth probe's two questions (experiments/truth_probe.py --oracle), with the data,
the network's init and the labels computed once and cached, so that each arm costs its fits only.

Arms are ``NAME=KEY=VALUE,KEY=VALUE`` with FitConfig fields (as ``--fit-option``), the stage
lengths (``steps=40+80``; ``tsteps=40+80``: ``TRANSL_STAGES``' parameters) or a named schedule (``schedule=transl``), the
orientation scheme (``scheme=depth|paper|release``, ``bins=O``), ``bg=image`` (the background
scored against a per-image estimate, the mean feature outside the init's kernel box dilated by
4 feature pixels, for both fits) and ``features=network`` (the
network's own features instead of the oracle's; then the scheme must be the network's) or
``features=render`` (oracle features labelled by the volume's own render at the truth: the
heaviest slot's kernel where the soft silhouette exceeds 0.5, what render-consistent
training targets would teach); ``bank=random`` fits oracle features drawn from a random unit
bank and background of the shipped shape (seed 0: rows of a kernel near orthogonal, as the
oracle demo's) instead of the shipped bank's; ``features=expected`` (the oracle demo's
features: the bank's rows weighted by the soft bins, rendered at the truth on the template,
normalised, with the demo's noise) and ``start=perturbed`` (the "fit" column starts from the
truth perturbed as the oracle demo's start, not from the network's init) put the oracle
demo's problem on these people. The oracle features of an arm
are experiments/fit_oracle.py's (the bank row of each visible body pixel's labelled kernel and bin,
the background feature elsewhere), labelled with the arm's own bins; a scheme other than the
network's reuses the shipped bank's rows as that scheme's rows (a perfect network for it would
emit them as well).

    PYTHONPATH=python:experiments:. python experiments/objective/oracle_ab.py --num 32 \\
        --arm paper=scheme=paper --arm depth=scheme=depth --out experiments/objective/ab.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from nbf.camera import feature_map_intrinsics, intrinsics_from_matrix
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.eval import evaluate_joints
from nbf.eval.report import paired_difference
from nbf.fit import (FIT_SCHEDULES, RELEASE_STAGES, FitConfig, Fitter, Stage,
                     parse_fit_option)
from nbf.fit.likelihood import background_score
from nbf.fit.pipeline import NBFPipeline
from nbf.fit.priors import project
from nbf.body.rotations import matrix_to_axis_angle
from nbf.inference.demo import _oracle_features, _perturb
from nbf.model.unet import OUTPUT_STRIDE
from nbf.nbv import NeuralBodyVolume, OrientationConfig
from nbf.nbv.labels import feature_labels

from fit_oracle import oracle_features
from truth_probe import axis_errors_mm, truth_on_template

KEEP = ("surface_map", "occlusion_mask", "smpl_joints3d", "keypoints3d", "pose", "betas",
        "transl", "K")


def prepare(pipe: NBFPipeline, num: int, seed: int, batch: int, cache: Path,
            occluder_prob: float = 0.0, population: str = "test") -> dict:
    if cache.is_file():
        return torch.load(cache, weights_only=True)
    data = SynthPeople(SynthConfig(num_samples=num, seed=seed, population=population,
                                   occluder_prob=occluder_prob))
    parts = []
    for b in DataLoader(data, batch_size=batch):
        K = intrinsics_from_matrix(b["K"].float())
        reg, feats = pipe.regress(b["image"].float(), K)
        truth = truth_on_template(pipe.body_model, b)
        parts.append({**{k: b[k] for k in KEEP}, "features": feats.half(),
                      "init_go": reg.global_orient, "init_bp": reg.body_pose,
                      "init_betas": reg.betas, "init_transl": reg.transl,
                      "init_lsp": reg.joints_lsp, "truth_go": truth[0], "truth_bp": truth[1],
                      "truth_betas": truth[2], "truth_transl": truth[3]})
    out = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    torch.save(out, cache)
    return out


def parse_arm(text: str):
    name, _, rest = text.partition("=")
    scheme, bins, opts, network, image_bg = None, None, {}, False, False
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        if k == "steps":  # the two stages' lengths, A+B (the release's stages)
            a, b = (int(x) for x in v.split("+"))
            opts["stages"] = (Stage(a, RELEASE_STAGES[0].params),
                              Stage(b, RELEASE_STAGES[1].params))
        elif k == "tsteps":  # the same with the translation free in stage 2 (TRANSL_STAGES)
            a, b = (int(x) for x in v.split("+"))
            opts["stages"] = (Stage(a, FIT_SCHEDULES["transl"][0].params),
                              Stage(b, FIT_SCHEDULES["transl"][1].params))
        elif k == "schedule":
            opts["stages"] = FIT_SCHEDULES[v]
        elif k == "bg":  # bg=image: the per-image background (image_background)
            image_bg = v == "image"
        elif k == "features":
            network = v
        elif k in ("bank", "start"):  # bank=random, start=perturbed (run_arm)
            opts["_" + k] = v
        elif k == "scheme":
            scheme = v
        elif k == "bins":
            bins = int(v)
        else:
            opts.update([parse_fit_option(item)])
    return name, scheme, bins, opts, network, image_bg


@torch.no_grad()
def render_oracle(nbv, bank, background, d, Kf, size):
    """Oracle features whose labels come from the volume itself: at each pixel the bank row of
    the heaviest render slot's kernel (and its hard bin) at the truth on the template, where
    the soft silhouette exceeds 0.5; the background feature elsewhere."""
    out = nbv(betas=d["truth_betas"], global_orient=d["truth_go"], body_pose=d["truth_bp"],
              transl=d["truth_transl"])
    r = nbv.render(out, out.orientation_weights, Kf, tuple(size))
    k = r.indices.gather(-1, r.weights.argmax(-1, keepdim=True))[..., 0].clamp_min(0)
    o = out.orientation_labels.gather(1, k.flatten(1)).view_as(k)
    body = r.weights.sum(-1) > 0.5
    f = torch.where(body[..., None], bank[k, o], torch.nn.functional.normalize(background, dim=0))
    return torch.nn.functional.normalize(f, dim=-1).permute(0, 3, 1, 2).contiguous()


BOX_DILATE = 4  # feature pixels around the init's kernel box left out of the background


class ImageBackgroundFitter(Fitter):
    """The fitter scoring the background against ``image_bg`` [B, D] (set per batch) instead
    of the bank's background feature."""

    image_bg = None

    def _inputs(self, *args):
        out = super()._inputs(*args)
        obs = out[0]
        return (obs, background_score(self.image_bg, obs), *out[2:])


@torch.no_grad()
def image_background(nbv, feats, Kf, go, bp, betas, transl, fallback):
    """[B, D]: the normalised mean of the features outside the init's kernel box dilated by
    BOX_DILATE feature pixels (``fallback`` where no pixel is left)."""
    B, D, h, w = feats.shape
    uv = project(nbv(betas=betas, global_orient=go, body_pose=bp, transl=transl).means, Kf)
    lo, hi = uv.min(1).values - BOX_DILATE, uv.max(1).values + BOX_DILATE  # B x 2
    xs = torch.arange(w, dtype=uv.dtype)[None, None, :]
    ys = torch.arange(h, dtype=uv.dtype)[None, :, None]
    inside = ((xs >= lo[:, 0, None, None]) & (xs <= hi[:, 0, None, None])
              & (ys >= lo[:, 1, None, None]) & (ys <= hi[:, 1, None, None]))
    out = (~inside).to(feats.dtype)  # B x h x w
    b = torch.einsum("bdhw,bhw->bd", feats, out)
    b = torch.where(out.sum((1, 2))[:, None] > 0, b, fallback.expand(B, D))
    return torch.nn.functional.normalize(b, dim=-1)


def run_arm(pipe, data, scheme, bins, opts, batch, network=False, image_bg=False):
    nbv = pipe.nbv
    if scheme is not None:
        O = bins or {"release": 3}.get(scheme, 4)
        nbv = NeuralBodyVolume.from_body_model(pipe.body_model, num_kernels=nbv.num_kernels,
                                               orientation=OrientationConfig(scheme, O))
    bank = pipe.bank.features.float()[:, :nbv.num_orientations].contiguous()
    background = pipe.bank.background_feature().float()
    opts = dict(opts)
    perturbed = opts.pop("_start", None) == "perturbed"
    if opts.pop("_bank", None) == "random":
        g = torch.Generator().manual_seed(0)
        bank = torch.nn.functional.normalize(torch.randn(bank.shape, generator=g), dim=-1)
        background = torch.nn.functional.normalize(torch.randn(bank.shape[-1], generator=g),
                                                   dim=0)
    cfg = dataclasses.replace(FitConfig(), **opts)
    make = ImageBackgroundFitter if image_bg else Fitter
    fit = make(nbv, bank, background, cfg, body_model=pipe.body_model)
    from_truth = make(nbv, bank, fit.background,
                        dataclasses.replace(cfg, flip_check=False, two_hypotheses=False),
                        body_model=pipe.body_model)
    shim = type("P", (), {"bank": type("B", (), {"features": bank,
                                                  "background_feature": lambda: background})})
    n = data["keypoints3d"].shape[0]
    g_demo = torch.Generator().manual_seed(1)  # the expected features' noise, the perturbation
    lsp = {"fit": [], "from_truth": []}
    extra = {"hypothesis": [], "loss_fit": [], "loss_from_truth": []}
    for s in range(0, n, batch):
        d = {k: v[s:s + batch] for k, v in data.items()}
        K = intrinsics_from_matrix(d["K"].float())
        Kf = feature_map_intrinsics(K, stride=OUTPUT_STRIDE)
        lab = feature_labels(nbv, d["surface_map"], d["occlusion_mask"],
                             d["smpl_joints3d"][..., :3].float(), stride=OUTPUT_STRIDE)
        if network == "network":
            feats = torch.nn.functional.normalize(d["features"].float(), dim=1)
        elif network == "render":
            feats = render_oracle(nbv, bank, fit.background, d, Kf, lab.kernel_map.shape[-2:])
        elif network == "expected":
            feats = _oracle_features(nbv, bank, fit.background, d["truth_go"], d["truth_bp"],
                                     d["truth_betas"], d["truth_transl"], Kf,
                                     lab.kernel_map.shape[-1], [(0, 0, 0)] * len(Kf), g_demo,
                                     OUTPUT_STRIDE)
        else:
            feats = oracle_features(shim, lab, d["features"].float())
        if image_bg:  # from the init's box, for both fits
            fit.image_bg = from_truth.image_bg = image_background(
                nbv, feats, Kf, d["init_go"], d["init_bp"], d["init_betas"], d["init_transl"],
                fit.background)
        if perturbed:
            bp0, tr0 = _perturb(matrix_to_axis_angle(d["truth_bp"]), d["truth_transl"], g_demo)
            r = fit.fit(feats, Kf, d["truth_go"], bp0, d["truth_betas"], tr0)
            with torch.no_grad():
                lsp.setdefault("start", []).append(pipe.body_model(
                    betas=d["truth_betas"], global_orient=d["truth_go"], body_pose=bp0,
                    transl=tr0).joints_lsp)
        else:
            r = fit.fit(feats, Kf, d["init_go"], d["init_bp"], d["init_betas"],
                        d["init_transl"])
        t = from_truth.fit(feats, Kf, d["truth_go"], d["truth_bp"], d["truth_betas"],
                           d["truth_transl"])
        lsp["fit"].append(r.joints_lsp)
        lsp["from_truth"].append(t.joints_lsp)
        extra["hypothesis"].append(r.hypothesis)
        extra["loss_fit"].append(r.loss)
        extra["loss_from_truth"].append(t.loss)
    return ({k: torch.cat(v) for k, v in lsp.items()},
            {k: torch.cat(v).tolist() for k, v in extra.items()})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num", type=int, default=32)
    p.add_argument("--seed", type=int, default=7000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--cache", default="/tmp/oracle_ab_cache.pt",
                   help="the prepared data (one file per --num, --seed, --occluder-prob, "
                   "--population)")
    p.add_argument("--occluder-prob", type=float, default=0.0,
                   help="the data engine's random occluder on this share of the images")
    p.add_argument("--population", default="test", choices=("test", "template"),
                   help="whose people: the test population's, or the template itself (issue "
                   "42's ≤ 8 mm from the truth)")
    p.add_argument("--arm", action="append", default=[])
    p.add_argument("--first", type=int, default=None, help="use the first N cached images only")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    pipe = NBFPipeline.from_pretrained(None)
    t0 = time.perf_counter()
    data = prepare(pipe, a.num, a.seed, a.batch, Path(a.cache), a.occluder_prob, a.population)
    if a.first:
        data = {k: v[:a.first] for k, v in data.items()}
    gt = data["keypoints3d"][..., :3].float().double()
    with torch.no_grad():
        truth_lsp = pipe.body_model(betas=data["truth_betas"], global_orient=data["truth_go"],
                                    body_pose=data["truth_bp"], transl=data["truth_transl"]
                                    ).joints_lsp
    base = {"init": data["init_lsp"], "truth": truth_lsp}
    per = {k: evaluate_joints(v.double(), gt).per_sample_mpjpe.numpy() for k, v in base.items()}
    out = {"num": a.num, "seed": a.seed, "population": a.population,
           "occluder_prob": a.occluder_prob, "prepare_s": round(time.perf_counter() - t0, 1),
           "init_mpjpe_mm": float(per["init"].mean()), "truth_mpjpe_mm": float(per["truth"].mean()),
           "arms": {}}
    print(f"init {per['init'].mean():.1f}  truth {per['truth'].mean():.1f}", flush=True)
    for text in a.arm:
        name, scheme, bins, opts, network, image_bg = parse_arm(text)
        t1 = time.perf_counter()
        lsp, extra = run_arm(pipe, data, scheme, bins, opts, a.batch, network, image_bg)
        m = {k: evaluate_joints(v.double(), gt).per_sample_mpjpe.numpy() for k, v in lsp.items()}
        arm = {"scheme": scheme or pipe.nbv.orientation.scheme,
               "fit_options": {k: (str(v) if k == "stages" else v) for k, v in opts.items()},
               "features": network or "oracle", "background": "image" if image_bg else "bank",
               "fit_mpjpe_mm": float(m["fit"].mean()),
               "from_truth_mpjpe_mm": float(m["from_truth"].mean()),
               "fit_minus_init_mm": paired_difference(per["init"], m["fit"]),
               **({"start_mpjpe_mm": float(m["start"].mean()),
                   "fit_minus_start_mm": paired_difference(m["start"], m["fit"])}
                  if "start" in m else {}),
               "from_truth_minus_truth_mm": paired_difference(per["truth"], m["from_truth"]),
               "from_truth_walk": axis_errors_mm(lsp["from_truth"], truth_lsp),
               "per_image": {**{k: v.tolist() for k, v in m.items()},
                             **extra},
               "seconds": round(time.perf_counter() - t1, 1)}
        out["arms"][name] = arm
        f, w = arm["fit_minus_init_mm"], arm["from_truth_minus_truth_mm"]
        print(f"{name:14s} fit−init {f['mean']:+6.1f} ({f['low']:+.1f} … {f['high']:+.1f})  "
              f"from truth +{w['mean']:5.1f} ({w['low']:+.1f} … {w['high']:+.1f})  "
              f"walk z {arm['from_truth_walk']['abs_z_mm']:.0f} mm  {arm['seconds']} s",
              flush=True)
    out["per_image_init"] = per["init"].tolist()
    out["per_image_truth"] = per["truth"].tolist()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
