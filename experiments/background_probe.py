"""Does the background model tell background pixels from the body? Per feature pixel of
held-out test people (no occluders), the best bank row's cosine against the background score,
for each background rule: ``mean`` (the cosine to the queue's normalised mean, the release's
and the fitter's default), ``max`` (the best cosine over the queue's entries), ``topK`` (the
mean of the K best). A pixel is called body where the bank wins. Against the true body mask
at 80 x 80 (labels from the engine's z-buffer): IoU, the share of background pixels called
body, and the share of body pixels called body.

The bank's best row is an upper bound on the fitter's object score at a pixel (the fitter
scores only the kernels rendered there), so this measures the background side alone.

    PYTHONPATH=python python experiments/background_probe.py --num 64 --seed 7000 \\
        --out experiments/results/background_probe_cpu.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from nbf.data.synth import SynthConfig, SynthPeople
from nbf.fit.pipeline import NBFPipeline
from nbf.nbv.labels import feature_labels

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402

TOPK = (16, 128)


@torch.no_grad()
def probe(weights, num: int, seed: int, device: torch.device, batch: int = 8,
          workers: int = 2) -> dict:
    pipe = NBFPipeline.from_pretrained(weights, device=device)  # the network with its NBV
    net, bank, nbv = pipe.net, pipe.bank, pipe.nbv
    data = SynthPeople(SynthConfig(num_samples=num, seed=seed, population="test",
                                   occluder_prob=0.0))
    rows = bank.rows().float()
    queue = F.normalize(bank.background.float(), dim=-1)
    mean = F.normalize(bank.background.float().mean(0), dim=0)
    names = ["mean", "max"] + [f"top{k}" for k in TOPK]
    counts = {n: dict(inter=0, union=0, bg_called_body=0) for n in names}
    body_px = bg_px = 0
    for b in DataLoader(data, batch_size=batch, num_workers=workers):
        b = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in b.items()}
        f = net(b["image"].float()).features.float().permute(0, 2, 3, 1)  # B h w D, unit
        lab = feature_labels(nbv, b["surface_map"], b["occlusion_mask"],
                             b["smpl_joints3d"][..., :3].float())
        body = lab.kernel_map >= 0
        s_obj = (f @ rows.T).amax(-1)
        s_q = f @ queue.T  # B h w M
        rules = {"mean": f @ mean, "max": s_q.amax(-1)}
        rules.update({f"top{k}": s_q.topk(k, -1).values.mean(-1) for k in TOPK})
        body_px += int(body.sum())
        bg_px += int((~body).sum())
        for n, s_bg in rules.items():
            called = s_obj > s_bg
            c = counts[n]
            c["inter"] += int((called & body).sum())
            c["union"] += int((called | body).sum())
            c["bg_called_body"] += int((called & ~body).sum())
    return {n: {"iou": c["inter"] / c["union"],
                "background_called_body": c["bg_called_body"] / bg_px,
                "body_called_body": c["inter"] / body_px} for n, c in counts.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="export_pretrained file (default: shipped)")
    p.add_argument("--num", type=int, default=64)
    p.add_argument("--seed", type=int, default=7000, help="the selection draw")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    dev = torch.device(a.device)
    t0 = time.perf_counter()
    res = probe(a.weights, a.num, a.seed, dev, workers=a.workers)
    for n, r in res.items():
        print(f"{n:7s} IoU {r['iou']:.3f}  background called body {r['background_called_body']:.3f}"
              f"  body called body {r['body_called_body']:.3f}")
    _meta.write_json(a.out, {"population": "test", "seed": a.seed, "num_images": a.num,
                             "weights": a.weights or "shipped", "rules": res,
                             "seconds": round(time.perf_counter() - t0, 1),
                             **_meta.run_info(dev)}, indent=1)


if __name__ == "__main__":
    main()
