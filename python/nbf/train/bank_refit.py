"""Re-estimating a trained network's feature bank, the network fixed.

During training the bank follows the network by momentum (φ ← normalize(0.9 φ + 0.1 x̄), one
batch mean a step), so at the last step each row is an average over the last ten or so batches,
taken while the network still moved. :func:`refit_bank` replaces every (kernel, orientation)
row by the normalised mean of the finished network's unit features over many training images:
the pixels the ground truth labels with that row, occluded pixels left out (the trainer's
counting, ``nbf.model.bank.label_ids``), summed in float64. Rows no image shows keep their
trained value; the background queue is kept as trained.

The images are synthetic training people (``population="train"``) without occluders, of a data
seed that training did not read: by default the network's own training data seed plus 900,000.
A sample's pose is drawn from (seed, index) whatever the population, so the offset is large:
data seed 0 + 1,000 would pose the refit people as the report draw's test people (seed 1000).
The network file written is the input's with the new bank (floating tensors stored as the
input's) and a ``bank_refit`` entry recording how it was made. ``nbf export --refit-bank N``
runs this after exporting.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Optional

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

REFIT_SEED_OFFSET = 900_000  # the default data seed: the training run's data seed + this


def refit_images(num_images: int, seed: int, crop_size: int = 320):
    """The images :func:`refit_bank` reads: synthetic training people without occluders."""
    from ..data.pipeline import PipelineConfig
    from ..data.synth import SynthConfig, SynthPeople

    return SynthPeople(SynthConfig(num_samples=num_images, seed=seed, population="train",
                                   occluder_prob=0.0, crop_size=crop_size,
                                   pipeline=PipelineConfig(crop_size=crop_size)))


def refit_bank(network: str | os.PathLike, out: str | os.PathLike, num_images: int = 4096,
               seed: Optional[int] = None, device: str = "cpu", batch_size: int = 16,
               workers: int = 2, progress: bool = True) -> dict:
    """Write ``out``: the network file ``network`` with its bank re-estimated over
    ``num_images`` synthetic training images of data seed ``seed`` (module doc). Returns the
    ``bank_refit`` record (images, seed, rows seen, the median cosine between old and new
    rows, seconds)."""
    from tqdm.auto import tqdm

    from ..body import load_template
    from ..errors import InputError, OutputError, check_device
    from ..model.bank import id_sums, label_ids
    from ..model.net import PRETRAINED_FORMAT, pretrained_from_blob
    from ..nbv import NeuralBodyVolume
    from ..nbv.labels import feature_labels

    if not isinstance(num_images, int) or num_images < 1:
        raise InputError(f"num_images must be a positive integer, got {num_images!r}",
                         arg="num_images")
    if batch_size < 1:
        raise InputError(f"batch_size must be >= 1, got {batch_size}", arg="batch_size")
    check_device(device)
    if Path(out).is_dir():
        raise OutputError(f"out {out} is a folder: name the network file to write", arg="out")
    if not Path(network).is_file():
        raise FileNotFoundError(f"no network file at {network}")
    try:
        blob = torch.load(network, map_location="cpu", weights_only=True)  # as stored
    except Exception:  # not a torch file at all, or one that needs unpickling code
        blob = None
    if not isinstance(blob, dict) or blob.get("format") != PRETRAINED_FORMAT:
        raise InputError(f"{network} is not an nbf network file (nbf export writes them)",
                         arg="network")
    trained = (blob.get("train_config") or {}).get("data", {})
    if seed is None:
        seed = int(trained.get("seed", 0)) + REFIT_SEED_OFFSET
    crop = int(trained.get("crop_size", 320))  # the crops the network was trained on
    dev = torch.device(device)
    net, bank = pretrained_from_blob(blob)
    net = net.to(dev)
    nbv = NeuralBodyVolume.from_settings(load_template(), blob["nbv"]).to(dev)
    N, O, D = bank.features.shape
    data = refit_images(num_images, seed, crop)
    sums = torch.zeros(N * O, D, dtype=torch.float64, device=dev)
    counts = torch.zeros(N * O, dtype=torch.float64, device=dev)
    t0 = time.perf_counter()
    loader = DataLoader(data, batch_size=batch_size, num_workers=workers)
    bar = tqdm(total=num_images, unit="img", desc="bank refit", disable=not progress)
    with torch.no_grad():
        for b in loader:
            b = {k: v.to(dev) for k, v in b.items() if isinstance(v, torch.Tensor)}
            feats = net(b["image"].float()).features.float()  # unit per pixel
            lab = feature_labels(nbv, b["surface_map"], b["occlusion_mask"],
                                 b["smpl_joints3d"][..., :3].float())
            ids = label_ids(lab.kernel_map, lab.orientation_map, lab.occluded_map, O)
            s, c = id_sums(feats, ids, N * O)
            sums += s.sum(0).double()
            counts += c.sum(0).double()
            bar.update(b["image"].shape[0])
    bar.close()
    old = bank.rows().clone()
    seen = (counts > 0).cpu()
    mean = (sums / counts.clamp(min=1)[:, None]).float().cpu()
    new = torch.where(seen[:, None], F.normalize(mean, dim=1), old)
    stored = blob["bank"]["features"].dtype
    record = {"num_images": num_images, "seed": seed, "population": "train", "crop_size": crop,
              "occluder_prob": 0.0, "rows_seen": int(seen.sum()), "rows": N * O,
              "median_cosine_old_new": (round(float((new * old).sum(1)[seen].median()), 4)
                                        if seen.any() else None),
              "seconds": round(time.perf_counter() - t0, 1)}
    blob["bank"] = {**blob["bank"], "features": new.reshape(N, O, D).to(stored)}
    blob["bank_refit"] = record
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, out)
    return record
