"""A/B of the loss options of issue 41 against the configuration they modify, on the same images.

Arms (each a training run of the same configuration, seed, data seed and steps, so every arm
reads the same images; only the loss differs):

* ``base``: the configuration as given;
* ``mirror``: ``loss.mirror_negative_weight = --mirror-weight`` (the mirror limb's rows as
  hard negatives of the contrastive term);
* ``foreground``: ``loss.foreground_weight = --foreground-weight`` (the fitter's
  foreground / background decision as a binary cross-entropy).

``train`` runs or resumes one arm (``OUT/ARM``; with ``--stop-after`` a chunk of it, so an arm
longer than a GPU call trains in several). ``score`` evaluates every finished arm under
``OUT`` on the same held-out images (clean test people, ``--seed``, default the selection draw
7000): per image the kernel top-1 and 1-ring shares of the visible pixels, the mirror-limb
share (limb pixels whose best bank row's kernel lies on the opposite side's limb) and the
regression's MPJPE / PA-MPJPE; then each arm's paired differences from ``base`` with 95 %
bootstrap intervals (``nbf.eval.report.paired_difference``). The winner is kept, the loser's
option deleted.

    PYTHONPATH=python:. python experiments/ab_loss_options.py train --arm base \\
        --config python/nbf/model/assets/nbf_net_context_train.toml --steps 2000 \\
        --batch 128 --out runs/ab [--init FILE] [--stop-after 480]
    PYTHONPATH=python:. python experiments/ab_loss_options.py score --out runs/ab \\
        --json experiments/results/ab_loss_options.json [--num 256] [--device cuda]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from nbf.body import load_template
from nbf.body.rotations import rot6d_to_matrix
from nbf.data.pipeline import PipelineConfig
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.eval import evaluate_joints
from nbf.eval.report import paired_difference
from nbf.model import load_pretrained
from nbf.model.bank import label_ids
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.labels import feature_labels
from nbf.nbv.limbs import LIMB_FLIP_PERMUTATION
from nbf.train.checkpoint import export_pretrained
from nbf.train.config import load_config
from nbf.train.trainer import train

ARMS = ("base", "mirror", "foreground")
METRICS = ("top1", "top1_kernel", "ring1", "mirror_share", "mpjpe", "pa_mpjpe")


def arm_config(args):
    cfg = load_config(args.config)
    loss = cfg.loss
    if args.arm == "mirror":
        loss = dataclasses.replace(loss, mirror_negative_weight=args.mirror_weight)
    elif args.arm == "foreground":
        loss = dataclasses.replace(loss, foreground_weight=args.foreground_weight)
    return dataclasses.replace(cfg, loss=loss, steps=args.steps or cfg.steps,
                               batch_size=args.batch or cfg.batch_size, init=args.init,
                               time_budget_s=0.0)


def cmd_train(args) -> None:
    out = Path(args.out) / args.arm
    resume = (out / "last.ckpt").is_file()
    tr = train(arm_config(args), out, resume=resume, show_progress=False,
               stop_after_s=args.stop_after)
    print(f"{args.arm}: step {tr.step} of {tr.config.steps}", flush=True)
    if tr.step >= tr.config.steps:
        export_pretrained(out / "last.ckpt", out / "net.pt")


@torch.no_grad()
def score_network(path: Path, data, device, workers: int) -> dict:
    """Metrics of one exported network on ``data``: per image (``per_image``, their means
    under ``mean``) and pooled over the visible pixels and images (``pooled``)."""
    net, bank = load_pretrained(path, map_location=device)
    net, bank = net.to(device).eval(), bank.to(device)
    blob = torch.load(path, map_location="cpu", weights_only=True)
    nbv = NeuralBodyVolume.from_settings(load_template(), blob["nbv"]).to(device)
    body = load_template().to(device)
    N, O, D = bank.features.shape
    rows = bank.features.reshape(N * O, D).float()
    near = nbv.adjacency_matrix() | torch.eye(N, dtype=torch.bool, device=device)
    limb = nbv.kernel_limb
    flip = torch.as_tensor(LIMB_FLIP_PERMUTATION, device=device)
    per = {k: [] for k in METRICS}
    pooled = {"pixels": 0, "top1": 0, "top1_kernel": 0, "ring1": 0, "limb_pixels": 0,
              "mirror": 0}
    preds, truths = [], []
    for b in DataLoader(data, batch_size=16, num_workers=workers):
        b = {k: v.to(device) for k, v in b.items() if isinstance(v, torch.Tensor)}
        out = net(b["image"].float())
        lab = feature_labels(nbv, b["surface_map"], b["occlusion_mask"],
                             b["smpl_joints3d"][..., :3].float())
        ids = label_ids(lab.kernel_map, lab.orientation_map, lab.occluded_map, O)
        f = out.features.float().permute(0, 2, 3, 1)  # B x h x w x D
        for i in range(f.shape[0]):
            sel = ids[i] >= 0
            t = ids[i][sel]
            best = (f[i][sel] @ rows.T).argmax(1)
            tk, bk = t // O, best // O
            n = max(int(sel.sum()), 1)
            per["top1"].append(float((best == t).sum()) / n)
            per["top1_kernel"].append(float((bk == tk).sum()) / n)
            per["ring1"].append(float(near[tk, bk].sum()) / n)
            sided = flip[limb[tk]] != limb[tk]
            mirrored = (limb[bk] == flip[limb[tk]]) & sided
            per["mirror_share"].append(float(mirrored.sum()) / max(int(sided.sum()), 1)
                                       if sided.any() else float("nan"))
            for k, v in (("pixels", sel.sum()), ("top1", (best == t).sum()),
                         ("top1_kernel", (bk == tk).sum()),
                         ("ring1", near[tk, bk].sum()), ("limb_pixels", sided.sum()),
                         ("mirror", mirrored.sum())):
                pooled[k] += int(v)
        R = rot6d_to_matrix(out.pose6d.float())
        posed = body(betas=out.betas.float(), global_orient=R[:, :1], body_pose=R[:, 1:])
        preds.append(posed.joints_lsp)
        truths.append(b["keypoints3d"][..., :3].float())
    m = evaluate_joints(torch.cat(preds), torch.cat(truths))
    per["mpjpe"] = m.per_sample_mpjpe.tolist()
    per["pa_mpjpe"] = m.per_sample_pa_mpjpe.tolist()
    per = {k: np.asarray(v, dtype=np.float64) for k, v in per.items()}
    shares = {"top1": pooled["top1"] / max(pooled["pixels"], 1),
              "top1_kernel": pooled["top1_kernel"] / max(pooled["pixels"], 1),
              "ring1": pooled["ring1"] / max(pooled["pixels"], 1),
              "mirror_share": pooled["mirror"] / max(pooled["limb_pixels"], 1)}
    return {"mean": {k: float(np.nanmean(v)) for k, v in per.items()}, "per_image": per,
            "pooled": {**pooled, **shares, "mpjpe": m.mpjpe, "pa_mpjpe": m.pa_mpjpe}}


def cmd_score(args) -> None:
    device = torch.device(args.device)
    data = SynthPeople(SynthConfig(num_samples=args.num, seed=args.seed, population="test",
                                   occluder_prob=0.0, crop_size=320,
                                   pipeline=PipelineConfig(crop_size=320)))
    arms = {a: Path(args.out) / a / "net.pt" for a in ARMS if (Path(args.out) / a / "net.pt").is_file()}
    if "base" not in arms:
        raise SystemExit(f"score: no finished base arm under {args.out} (base/net.pt)")
    scores = {a: score_network(p, data, device, args.workers) for a, p in arms.items()}
    report = {"draw": {"population": "test", "seed": args.seed, "num": args.num, "clean": True},
              "commit": _commit(), "torch": torch.__version__,
              "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
              "sign": "paired_vs_base: mean of the arm's change, negative where the arm is "
                      "better (higher top1 / ring1, lower mirror share and errors)",
              "arms": {}}
    for a, s in scores.items():
        cfg = json.loads((Path(args.out) / a / "config.json").read_text())
        entry = {"loss": cfg["loss"], "steps": cfg["steps"], "batch_size": cfg["batch_size"],
                 "images_seen": cfg["steps"] * cfg["batch_size"], "mean": s["mean"]}
        if a != "base":
            # shares: higher is better for top1 / ring1, so their difference is base − arm
            entry["paired_vs_base"] = {
                k: paired_difference(s["per_image"][k], scores["base"]["per_image"][k])
                if k in ("top1", "ring1") else
                paired_difference(scores["base"]["per_image"][k], s["per_image"][k])
                for k in METRICS}
        report["arms"][a] = entry
        print(a, {k: round(v, 4) for k, v in s["mean"].items()}, flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=1) + "\n")


def _commit() -> str:
    try:
        return subprocess.check_output(["git", "rev-parse", "HEAD"], text=True,
                                       stderr=subprocess.DEVNULL).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--arm", choices=ARMS, required=True)
    t.add_argument("--config", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--steps", type=int, default=0, help="0: the config's")
    t.add_argument("--batch", type=int, default=0, help="0: the config's")
    t.add_argument("--init", default=None, help="a network file every arm starts from")
    t.add_argument("--stop-after", type=float, default=None)
    t.add_argument("--mirror-weight", type=float, default=4.0)
    t.add_argument("--foreground-weight", type=float, default=0.5)
    s = sub.add_parser("score")
    s.add_argument("--out", required=True)
    s.add_argument("--json", required=True)
    s.add_argument("--num", type=int, default=256)
    s.add_argument("--seed", type=int, default=7000)
    s.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    s.add_argument("--workers", type=int, default=4)
    args = p.parse_args()
    cmd_train(args) if args.cmd == "train" else cmd_score(args)


if __name__ == "__main__":
    main()
