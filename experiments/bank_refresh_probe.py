"""Does re-estimating the feature bank from many crops, after training, name kernels better?

Training keeps each bank row as a momentum average (0.9) of its batches' mean features, so a
row tracks about the last ten batches of a moving network. This probe runs an exported network
on ``--num`` clean crops of the ``train`` population (a data seed no stage read), sums the
features of every row's visible pixels, and writes the network again with each seen row set to
its normalised mean (rows no pixel saw keep theirs). Score both with experiments/gates.py.

    PYTHONPATH=python:. python experiments/bank_refresh_probe.py --weights NET.pt \\
        --out /tmp/net_refreshed.pt [--num 1024] [--seed 12]
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from nbf.body import load_template
from nbf.data.pipeline import PipelineConfig
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.model import load_pretrained
from nbf.model.bank import id_sums, label_ids
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.labels import feature_labels


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--num", type=int, default=1024)
    p.add_argument("--seed", type=int, default=12)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    net, bank = load_pretrained(args.weights, map_location="cpu")
    net.eval()
    blob = torch.load(args.weights, map_location="cpu", weights_only=True)
    nbv = NeuralBodyVolume.from_settings(load_template(), blob["nbv"])
    N, O, D = bank.features.shape
    data = SynthPeople(SynthConfig(num_samples=args.num, seed=args.seed, population="train",
                                   occluder_prob=0.0, crop_size=320,
                                   pipeline=PipelineConfig(crop_size=320)))
    sums, counts = torch.zeros(N * O, D, dtype=torch.float64), torch.zeros(N * O, dtype=torch.float64)
    with torch.no_grad():
        for b in DataLoader(data, batch_size=16, num_workers=args.workers):
            out = net(b["image"].float())
            lab = feature_labels(nbv, b["surface_map"], b["occlusion_mask"],
                                 b["smpl_joints3d"][..., :3].float())
            ids = label_ids(lab.kernel_map, lab.orientation_map, lab.occluded_map, O)
            s, c = id_sums(out.features.float(), ids, N * O)
            sums += s.sum(0).double()
            counts += c.sum(0).double()
    seen = counts > 0
    old = bank.features.reshape(N * O, D).float()
    new = torch.where(seen[:, None], F.normalize(sums.float(), dim=1), old)
    cos = (new * old).sum(1)[seen]
    blob["bank"] = dict(blob["bank"], features=new.reshape(N, O, D).to(
        blob["bank"]["features"].dtype))
    torch.save(blob, args.out)
    print(json.dumps({"rows_seen": int(seen.sum()), "rows": N * O,
                      "pixels": int(counts.sum()),
                      "cos_old_new_median": float(cos.median()),
                      "cos_old_new_p10": float(cos.quantile(0.1))}))


if __name__ == "__main__":
    main()
