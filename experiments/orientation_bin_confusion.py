"""Where the orientation bin is lost: top-1 kernel against top-1 row, by the limb's depth.

On clean test people, for the visible pixels whose best bank row has the pixel's own kernel
(top-1 kernel), the confusion of the true orientation bin (signed depth sectors of the limb's
direction l_z, split at −0.3, 0, 0.3) against the best row's bin, and the share of those pixels
with the right bin as a function of |l_z − nearest split|: near a split the label is a coin the
image can hardly call. Writes a JSON.

    PYTHONPATH=python:. python experiments/orientation_bin_confusion.py --weights W \\
        --seed 7000 --num 64 --out experiments/results/orientation_bins/stage7.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from nbf.body import load_template
from nbf.data.pipeline import PipelineConfig
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.model import load_pretrained
from nbf.model.bank import label_ids
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.labels import feature_labels
from nbf.nbv.limbs import limb_directions

EDGES = (0.0, 0.05, 0.1, 0.2, 0.4, 1.01)  # |l_z − nearest split| bands


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--seed", type=int, default=7000)
    p.add_argument("--num", type=int, default=64)
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    net, bank = load_pretrained(args.weights)
    blob = torch.load(args.weights, map_location="cpu", weights_only=True)
    nbv = NeuralBodyVolume.from_settings(load_template(), blob["nbv"])
    N, O, D = bank.features.shape
    rows = bank.features.reshape(N * O, D).float()
    data = SynthPeople(SynthConfig(num_samples=args.num, seed=args.seed, population="test",
                                   occluder_prob=0.0, crop_size=320,
                                   pipeline=PipelineConfig(crop_size=320)))
    conf = np.zeros((O, O), np.int64)
    band_hit = np.zeros(len(EDGES) - 1)
    band_all = np.zeros(len(EDGES) - 1)
    pixels = top1 = top1k = 0
    splits = torch.tensor([-0.3, 0.0, 0.3])
    for b in DataLoader(data, batch_size=16, num_workers=args.workers):
        with torch.no_grad():
            f = net(b["image"].float()).features.float().permute(0, 2, 3, 1)
        joints = b["smpl_joints3d"][..., :3].float()
        lab = feature_labels(nbv, b["surface_map"], b["occlusion_mask"], joints)
        ids = label_ids(lab.kernel_map, lab.orientation_map, lab.occluded_map, O)
        lz = limb_directions(joints.to(nbv.rest_means.dtype))[..., 2]  # B x limbs
        kz = lz[:, nbv.kernel_limb]  # B x N
        for i in range(f.shape[0]):
            sel = ids[i] >= 0
            t = ids[i][sel]
            best = (f[i][sel] @ rows.T).argmax(1)
            tk, bk = t // O, best // O
            pixels += int(sel.sum())
            top1 += int((best == t).sum())
            ok = bk == tk
            top1k += int(ok.sum())
            tb, pb = (t % O)[ok], (best % O)[ok]
            np.add.at(conf, (tb.numpy(), pb.numpy()), 1)
            dist = (kz[i][tk[ok]][:, None] - splits[None]).abs().min(1).values.numpy()
            band = np.clip(np.digitize(dist, EDGES) - 1, 0, len(EDGES) - 2)
            np.add.at(band_all, band, 1)
            np.add.at(band_hit, band, (tb == pb).numpy().astype(float))
    report = {"weights": args.weights, "draw": {"seed": args.seed, "num": args.num},
              "pixels": pixels, "top1": top1 / pixels, "top1_kernel": top1k / pixels,
              "bin_right_given_kernel": float(np.trace(conf) / conf.sum()),
              "confusion_true_rows_pred_cols": conf.tolist(),
              "by_distance_to_split": [
                  {"band": [EDGES[j], EDGES[j + 1]], "share_of_pixels": band_all[j] / band_all.sum(),
                   "bin_right": band_hit[j] / max(band_all[j], 1)} for j in range(len(EDGES) - 1)]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
