"""Does the frozen network's feature map carry the pose? A new regression head on it.

Stage 5's own head read part of the global orientation and none of the articulation (docs/eval.md,
"What a constant scores"). That is either the U-Net's features, which hold no more, or the
head, which reads them through a global average pool and from the rest pose. This probe tells
them apart without training the U-Net: it freezes the U-Net of ``--weights``, caches the maps
the head reads (bottleneck and decoder stages, average-pooled to ``--cache-grid`` cells a side)
for ``--train-chunks`` × ``--train-num`` augmented training images (train people, seed
``--train-seed``, occluders as in training; each chunk a file under ``--cache``) and for
``--val-num`` clean test images (seed ``--val-seed``, the selection draw), then trains a fresh
:class:`IterativeRegressor` on ``--grid`` cells a side (1: a global pool, stage 5's input)
with the trainer's regression terms and weights, starting from ``--init``:

* ``rest``: the package's start (``nbf.model.head.mean_parameters``);
* ``mean``: the body joints at the training mean pose (per-joint chordal mean of 1,024
  training draws of seed 500), as SPIN and HMR start theirs.

It prints and writes the held-out MPJPE / PA-MPJPE of the file's own head and of the new one
every ``--eval-every`` steps, with per-sample errors for paired comparisons; the cached
vectors carry one augmentation per image, so the training error shows the overfitting.
``--export FILE`` writes ``--weights`` with the new head in place of its own (``head_grid``
in its config, the recipe under ``head_refit``).

    PYTHONPATH=python:. python experiments/head_probe.py --out F.json [--grid 2] [--init mean] \
        [--train-chunks 3] [--steps 6000] [--cache DIR] [--export FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from torch.utils.data import DataLoader, Subset

from nbf.body import load_template
from nbf.body.rotations import axis_angle_to_matrix, matrix_to_rot6d, rot6d_to_matrix
from nbf.data import AugmentConfig
from nbf.data.pipeline import REFERENCE_CROP, PipelineConfig
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.eval import evaluate_joints
from nbf.model import load_pretrained
from nbf.model.net import PRETRAINED_PATH, read_pretrained
from nbf.model.head import IterativeRegressor, mean_parameters
from nbf.nbv import NeuralBodyVolume
from nbf.train import losses as L
from nbf.train.config import LossSettings
from nbf.train.trainer import REGRESSION_TERMS

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402

TRAIN_KEYS = ("pose", "betas", "smpl_joints3d", "smpl_joints2d", "has_smpl", "has_smpl_joints")
CACHED_TRAIN_KEYS = TRAIN_KEYS + ("keypoints3d",)  # the last for the training error only


@torch.no_grad()
def cache_features(net, data, batch: int, workers: int, keys, grid: int) -> dict:
    """``grid`` [N, C, G, G]: the maps the head reads, average-pooled to G × G cells (G = 1:
    the head's own input), and the batch entries ``keys`` of every sample."""
    out = {k: [] for k in keys}
    out["grid"] = []
    loader = DataLoader(data, batch_size=batch, num_workers=workers)
    t0 = time.perf_counter()
    for i, b in enumerate(loader):
        u = net.unet(b["image"].float())
        maps = (u.bottleneck,) + tuple(u.decoder)
        out["grid"].append(torch.cat([F.adaptive_avg_pool2d(m, grid) for m in maps], dim=1))
        for k in keys:
            out[k].append(b[k])
        if i % 20 == 0:
            print(f"  cached {min((i + 1) * batch, len(data))}/{len(data)} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    return {k: torch.cat(v) for k, v in out.items()}


def load_or_cache(path, make):
    if path is not None and Path(path).is_file():
        return torch.load(path, weights_only=True)
    d = make()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        torch.save(d, path)
    return d


def training_mean_parameters(num: int = 1024, seed: int = 500) -> torch.Tensor:
    """``mean_parameters`` with the body joints' rotations replaced by their per-joint chordal
    mean over ``num`` training draws. The root keeps the upright, camera-facing start: people
    face every way in the engine, so the mean root rotation is ill-defined."""
    data = SynthPeople(SynthConfig(num_samples=num, seed=seed, population="train",
                                   occluder_prob=0.0))
    rot = torch.zeros(24, 3, 3, dtype=torch.float64)
    for i in range(num):
        rot += axis_angle_to_matrix(data[i]["pose"].double().reshape(24, 3))
    u, _, vt = torch.linalg.svd(rot / num)
    d = torch.sign(torch.linalg.det(u @ vt))
    fix = torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1)  # det +1: a rotation
    mean_rot = u @ torch.diag_embed(fix) @ vt
    p = mean_parameters()
    p[6:24 * 6] = matrix_to_rot6d(mean_rot[1:].float()).reshape(-1)
    return p


@torch.no_grad()
def predict_lsp(head, pooled, body, chunk: int = 256) -> torch.Tensor:
    preds = []
    for s in range(0, len(pooled), chunk):
        theta = head.regress(pooled[s:s + chunk])
        R = rot6d_to_matrix(theta[0])
        preds.append(body(betas=theta[1], global_orient=R[:, :1], body_pose=R[:, 1:]).joints_lsp)
    return torch.cat(preds)


def per_sample(pred, truth) -> dict:
    m = evaluate_joints(pred, truth)
    return {"mpjpe_mm": m.mpjpe, "pa_mpjpe_mm": m.pa_mpjpe,
            "per_sample_mpjpe_mm": [round(float(x), 2) for x in m.per_sample_mpjpe],
            "per_sample_pa_mpjpe_mm": [round(float(x), 2) for x in m.per_sample_pa_mpjpe]}


def export_with_head(head: IterativeRegressor, a) -> None:
    """The pretrained file of ``--weights`` with the new head, stored as the file stores its
    tensors (bf16), ``net_config.head_grid`` set and how the head was made under
    ``head_refit`` (the U-Net, bank and ``train_config`` are the file's own)."""
    if a.init != "rest":
        raise SystemExit("--export needs --init rest: the head's start is not stored in the file")
    raw = torch.load(a.weights or PRETRAINED_PATH, map_location="cpu", weights_only=True)
    dtype = raw["net"]["head.out.weight"].dtype  # as the file stores it
    out = dict(raw)
    out["net"] = {k: v for k, v in raw["net"].items() if not k.startswith("head.")}
    out["net"].update({f"head.{k}": v.detach().to(dtype) for k, v in head.state_dict().items()})
    out["net_config"] = dict(raw["net_config"], head_grid=a.grid)
    out["head_refit"] = {"script": "experiments/head_probe.py", "grid": a.grid, "init": a.init,
                         "train_population": "train", "train_seed": a.train_seed,
                         "train_images": a.train_num * a.train_chunks, "steps": a.steps,
                         "batch": a.batch, "lr": a.lr, "weight_decay": a.weight_decay,
                         "seed": a.seed, "selected_on": f"test seed {a.val_seed}, {a.val_num}"}
    Path(a.export).parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, a.export)
    print(f"wrote {a.export}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="pretrained file (default: the shipped one)")
    p.add_argument("--init", choices=("rest", "mean"), default="rest")
    p.add_argument("--train-num", type=int, default=4096)
    p.add_argument("--train-chunks", type=int, default=1,
                   help="training images: this many chunks of --train-num, each cached apart")
    p.add_argument("--train-seed", type=int, default=600)
    p.add_argument("--val-num", type=int, default=128)
    p.add_argument("--val-seed", type=int, default=7000)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-grid", type=int, default=4,
                   help="cells a side of the cached maps (the head's input is pooled from them)")
    p.add_argument("--grid", type=int, default=1,
                   help="cells a side the new head reads (1: a global pool)")
    p.add_argument("--cache", default=None, help="folder for the cached vectors (reused)")
    p.add_argument("--save-head", default=None, help="write the trained head's state here")
    p.add_argument("--load-head", default=None, help="a head saved by --save-head: no training")
    p.add_argument("--export", default=None,
                   help="write --weights with its head replaced by the new one (a pretrained file)")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    torch.manual_seed(a.seed)
    t0 = time.perf_counter()
    net, _ = load_pretrained(a.weights)
    blob = read_pretrained(a.weights)
    nbv = NeuralBodyVolume.from_settings(load_template(), blob["nbv"])
    body = load_template()
    crop = REFERENCE_CROP
    cache = Path(a.cache) if a.cache else None
    # caches are named by the file's content: another network never reads them
    tag = hashlib.sha1(Path(a.weights or PRETRAINED_PATH).read_bytes()).hexdigest()[:10]

    def train_chunk(k):
        data = SynthPeople(SynthConfig(
            num_samples=(k + 1) * a.train_num, seed=a.train_seed, population="train",
            occluder_prob=0.25, crop_size=crop,
            pipeline=PipelineConfig(crop_size=crop, augment=AugmentConfig())))
        part = Subset(data, range(k * a.train_num, (k + 1) * a.train_num))
        name = f"{tag}_train_s{a.train_seed}_n{a.train_num}_g{a.cache_grid}"
        return load_or_cache(cache / f"{name}{f'_c{k}' if k else ''}.pt" if cache else None,
                             lambda: cache_features(net, part, 32, a.workers,
                                                    CACHED_TRAIN_KEYS, a.cache_grid))

    chunks = [train_chunk(k) for k in range(a.train_chunks)]
    train = {key: torch.cat([c[key] for c in chunks]) for key in chunks[0]}
    del chunks
    val = load_or_cache(
        cache / f"{tag}_val_s{a.val_seed}_n{a.val_num}_g{a.cache_grid}.pt" if cache else None,
        lambda: cache_features(net, SynthPeople(SynthConfig(
            num_samples=a.val_num, seed=a.val_seed, population="test", occluder_prob=0.0,
            crop_size=crop, pipeline=PipelineConfig(crop_size=crop))),
            32, a.workers, ("keypoints3d",), a.cache_grid))
    for g in (a.grid, net.head.grid):
        if a.cache_grid % g:
            raise SystemExit(f"grid {g} must divide --cache-grid {a.cache_grid}")
    for d in (train, val):  # the file's own head's input and the new head's
        d["own"] = F.adaptive_avg_pool2d(d["grid"], net.head.grid).flatten(1)
        d["x"] = F.adaptive_avg_pool2d(d.pop("grid"), a.grid).flatten(1)
    truth = val["keypoints3d"][..., :3].float()
    print(f"cached {len(train['x'])} train / {len(truth)} val vectors "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)

    if a.steps == 0 and not a.load_head:
        return  # caching only
    shipped = per_sample(predict_lsp(net.head, val["own"], body), truth)
    print(f"the file's head: MPJPE {shipped['mpjpe_mm']:.1f}  "
          f"PA-MPJPE {shipped['pa_mpjpe_mm']:.1f}")
    head = IterativeRegressor((train["x"].shape[1],), net.config.head_hidden,
                              net.config.head_iterations)
    if a.init == "mean":
        head.mean.copy_(training_mean_parameters())
    if a.load_head:  # evaluate (and export) a head trained before, no training
        head.load_state_dict(torch.load(a.load_head, weights_only=True))
    steps = 0 if a.load_head else a.steps
    start = per_sample(predict_lsp(head, val["x"], body), truth)
    what = "loaded" if a.load_head else "at its start"
    print(f"new head {what} ({a.init}): MPJPE {start['mpjpe_mm']:.1f}  "
          f"PA-MPJPE {start['pa_mpjpe_mm']:.1f}")
    opt = torch.optim.AdamW(head.parameters(), lr=a.lr, weight_decay=a.weight_decay)
    cosine = lambda s: 0.5 * (1 + math.cos(math.pi * s / max(steps, 1)))  # noqa: E731
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / 100) * cosine(s))
    lc = LossSettings()
    n = len(train["x"])
    gen = torch.Generator().manual_seed(a.seed)
    curve = []
    for step in range(steps):
        idx = torch.randint(0, n, (a.batch,), generator=gen)
        b = {k: train[k][idx] for k in TRAIN_KEYS}
        pose6d, betas, cam = head.regress(train["x"][idx])
        rot = rot6d_to_matrix(pose6d)
        joints = nbv(betas=betas, global_orient=rot[:, 0], body_pose=rot[:, 1:]).joints
        terms = L.regression_losses(rot, betas, cam, joints, b, crop)
        loss = sum(getattr(lc, k) * terms[k] for k in REGRESSION_TERMS)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % a.eval_every == 0 or step + 1 == steps:
            head.eval()
            r = per_sample(predict_lsp(head, val["x"], body), truth)
            head.train()
            tr = per_sample(predict_lsp(head, train["x"][:512], body),
                            train["keypoints3d"][:512, :, :3].float())
            curve.append({"step": step + 1, "loss": loss.item(), "val_mpjpe_mm": r["mpjpe_mm"],
                          "val_pa_mpjpe_mm": r["pa_mpjpe_mm"],
                          "train_mpjpe_mm": tr["mpjpe_mm"], "train_pa_mpjpe_mm": tr["pa_mpjpe_mm"]})
            print(f"step {step + 1}: loss {loss.item():.2f}  val MPJPE {r['mpjpe_mm']:.1f}  "
                  f"PA-MPJPE {r['pa_mpjpe_mm']:.1f} | train {tr['mpjpe_mm']:.1f} / "
                  f"{tr['pa_mpjpe_mm']:.1f}  ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
    if not curve:
        r = start
    if a.save_head:
        torch.save(head.state_dict(), a.save_head)
    if a.export:
        export_with_head(head, a)
    res = {"weights": a.weights or "shipped", "init": a.init, "grid": a.grid, "train_num": n,
           "train_seed": a.train_seed, "train_population": "train", "val_seed": a.val_seed,
           "val_num": len(truth), "val_population": "test", "steps": a.steps, "batch": a.batch,
           "lr": a.lr, "shipped_head": shipped, "new_head_start": start, "new_head": r,
           "curve": curve, "seconds": round(time.perf_counter() - t0, 1),
           "device": _meta.cpu_model(), "torch": torch.__version__, "commit": _meta.git_commit()}
    _meta.write_json(a.out, res, indent=1)


if __name__ == "__main__":
    main()
