"""Probe: a bank fitted to name each pixel's row (softmax cross-entropy), the network fixed.

The bank refit (``nbf.train.bank_refit``) sets each (kernel, orientation) row to the mean of the
features that carry its label. Top-1 is an argmax over all rows, so a row that sits at its
class mean can still lose its pixels to a neighbour's row. This probe caches the fixed
network's unit features on the visible pixels of ``--train`` synthetic training people (the
refit's images: population ``train``, no occluders, data seed = the network's + 900,000), then
fits the rows by Adam on the cross-entropy of the right row among all N·O rows (cosine / τ,
rows renormalised), starting from the mean rows of the same pixels. It reports top-1 on the
pixels of ``--held`` further training images (a different slice of that stream) for the mean
rows and for the fitted rows every ``--every`` steps, and writes network files with either
bank (``--out-mean``, ``--out-fitted``) for ``experiments/gates.py`` / ``bank_refit_ab.py``.

    PYTHONPATH=python:. python experiments/bank_discriminative_probe.py nbf_net.pt \\
        --train 1536 --held 256 --out-json experiments/results/bank_discriminative/probe.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Subset

from nbf.body import load_template
from nbf.model.bank import label_ids
from nbf.model.net import pretrained_from_blob
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.labels import feature_labels
from nbf.train.bank_refit import REFIT_SEED_OFFSET, refit_images


@torch.no_grad()
def cache(net, nbv, data, O, device, workers):
    feats, ids = [], []
    for b in DataLoader(data, batch_size=16, num_workers=workers):
        b = {k: v.to(device) for k, v in b.items() if isinstance(v, torch.Tensor)}
        f = net(b["image"].float()).features.float().permute(0, 2, 3, 1)
        lab = feature_labels(nbv, b["surface_map"], b["occlusion_mask"],
                             b["smpl_joints3d"][..., :3].float())
        i = label_ids(lab.kernel_map, lab.orientation_map, lab.occluded_map, O)
        sel = i >= 0
        feats.append(f[sel].cpu())
        ids.append(i[sel].cpu())
    return torch.cat(feats), torch.cat(ids)


def top1(f, t, rows, chunk=65536):
    hit = 0
    for s in range(0, f.shape[0], chunk):
        hit += int(((f[s:s + chunk] @ rows.T).argmax(1) == t[s:s + chunk]).sum())
    return hit / max(f.shape[0], 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("network")
    p.add_argument("--train", type=int, default=1536)
    p.add_argument("--held", type=int, default=256)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch", type=int, default=32768, help="pixels a step")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--tau", type=float, default=0.07)
    p.add_argument("--every", type=int, default=50)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out-json", required=True)
    p.add_argument("--out-mean")
    p.add_argument("--out-fitted")
    p.add_argument("--cache", help="a file holding the cached pixels (written if absent)")
    args = p.parse_args()
    torch.manual_seed(0)
    dev = torch.device(args.device)
    blob = torch.load(args.network, map_location="cpu", weights_only=True)
    net, bank = pretrained_from_blob(blob)
    net = net.to(dev).eval()
    nbv = NeuralBodyVolume.from_settings(load_template(), blob["nbv"]).to(dev)
    N, O, D = bank.features.shape
    seed = int((blob.get("train_config") or {}).get("data", {}).get("seed", 0)) + REFIT_SEED_OFFSET
    data = refit_images(args.train + args.held, seed)
    t0 = time.perf_counter()
    if args.cache and Path(args.cache).is_file():
        ft, it, fh, ih = torch.load(args.cache)
    else:
        ft, it = cache(net, nbv, Subset(data, range(args.train)), O, dev, args.workers)
        fh, ih = cache(net, nbv, Subset(data, range(args.train, args.train + args.held)), O,
                       dev, args.workers)
        if args.cache:
            torch.save((ft, it, fh, ih), args.cache)
    t_cache = time.perf_counter() - t0
    print(f"cached {ft.shape[0]} train / {fh.shape[0]} held pixels in {t_cache:.0f} s", flush=True)
    old = bank.rows().float().clone()
    R = N * O
    sums = torch.zeros(R, D, dtype=torch.float64).index_add_(0, it, ft.double())
    counts = torch.bincount(it, minlength=R)
    seen = counts > 0
    mean = torch.where(seen[:, None], F.normalize(sums.float(), dim=1), old)
    hist = {"trained_bank": top1(fh, ih, old), "mean_rows": top1(fh, ih, mean)}
    print(f"held top-1: trained bank {hist['trained_bank']:.4f}, mean rows {hist['mean_rows']:.4f}",
          flush=True)
    W = mean.clone().requires_grad_(True)
    opt = torch.optim.Adam([W], lr=args.lr)
    curve = []
    for step in range(1, args.steps + 1):
        j = torch.randint(0, ft.shape[0], (args.batch,))
        rows = torch.where(seen[:, None], F.normalize(W, dim=1), old)
        loss = F.cross_entropy(ft[j] @ rows.T / args.tau, it[j])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % args.every == 0 or step == args.steps:
            with torch.no_grad():
                rows = torch.where(seen[:, None], F.normalize(W, dim=1), old)
                h = top1(fh, ih, rows)
                cos = float((rows * mean).sum(1)[seen].median())
            curve.append({"step": step, "loss": float(loss.detach()), "held_top1": h,
                          "median_cos_to_mean": cos})
            print(f"step {step}: loss {float(loss.detach()):.4f}, held top-1 {h:.4f}, cos {cos:.4f}",
                  flush=True)
    fitted = torch.where(seen[:, None], F.normalize(W.detach(), dim=1), old)
    stored = blob["bank"]["features"].dtype
    for path, rows in ((args.out_mean, mean), (args.out_fitted, fitted)):
        if path:
            b2 = dict(blob)
            b2["bank"] = {**blob["bank"], "features": rows.reshape(N, O, D).to(stored)}
            torch.save(b2, path)
    rec = {"network": args.network, "seed": seed, "train_images": args.train,
           "held_images": args.held, "train_pixels": int(ft.shape[0]),
           "held_pixels": int(fh.shape[0]), "rows_seen": int(seen.sum()),
           "steps": args.steps, "batch_pixels": args.batch, "lr": args.lr, "tau": args.tau,
           "cache_seconds": round(t_cache, 1), "held_top1": hist, "curve": curve,
           "torch": torch.__version__, "device": str(dev)}
    Path(args.out_json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out_json).write_text(json.dumps(rec, indent=1) + "\n")


if __name__ == "__main__":
    main()
