"""Re-estimating a trained network's feature bank, the network fixed.

During training the bank follows the network by momentum (φ ← normalize(0.9 φ + 0.1 x̄), one
batch mean a step), so at the last step each row is an average over the last ten or so batches,
taken while the network still moved. :func:`refit_bank` replaces every (kernel, orientation)
row by the normalised mean of the finished network's unit features over many training images:
the pixels the ground truth labels with that row, occluded pixels left out (the trainer's
counting, ``nbf.model.bank.label_ids``), summed in float64. Rows no image shows keep their
trained value; the background queue is kept as trained.

With ``method="softmax"`` the mean rows are only the start: the rows are then fitted so that
each pixel's own row wins the comparison with all N·O rows, by Adam on the softmax
cross-entropy of the cosines over ``temperature`` (the contrastive loss's, 0.07), on the pixels
of the first images, rows renormalised at every step. The images' last ``held_share`` are held
out: every ``check_every`` steps the rows' top-1 on their pixels is measured, and the rows that
scored best are kept (the mean rows when no step beats them). A mean row sits at its pixels'
centre; a fitted one is also pushed away from the rows its pixels are mistaken for, the
orientation rows of its own kernel first (docs/training.md, under ``nbf export``).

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
REFIT_METHODS = ("mean", "softmax")


def refit_images(num_images: int, seed: int, crop_size: int = 320):
    """The images :func:`refit_bank` reads: synthetic training people without occluders."""
    from ..data.pipeline import PipelineConfig
    from ..data.synth import SynthConfig, SynthPeople

    return SynthPeople(SynthConfig(num_samples=num_images, seed=seed, population="train",
                                   occluder_prob=0.0, crop_size=crop_size,
                                   pipeline=PipelineConfig(crop_size=crop_size)))


def refit_bank(network: str | os.PathLike, out: str | os.PathLike, num_images: int = 4096,
               seed: Optional[int] = None, device: str = "cpu", batch_size: int = 16,
               workers: int = 2, progress: bool = True, method: str = "mean",
               steps: int = 300, lr: float = 2e-3, temperature: float = 0.07,
               batch_pixels: int = 32768, held_share: float = 0.125,
               check_every: int = 25) -> dict:
    """Write ``out``: the network file ``network`` with its bank re-estimated over
    ``num_images`` synthetic training images of data seed ``seed`` (module doc): ``method``
    "mean" or "softmax" (then ``steps`` Adam steps at ``lr`` on ``batch_pixels`` random pixels
    each, the last ``held_share`` of the images held out and checked every ``check_every``
    steps). Returns the ``bank_refit`` record (images, seed, rows seen, the median cosine
    between old and new rows, seconds; for "softmax" also the held-out top-1 of the trained,
    mean and kept rows, the step kept and the checks)."""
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
    if method not in REFIT_METHODS:
        raise InputError(f"method must be one of {', '.join(REFIT_METHODS)}, got {method!r}",
                         arg="method")
    held = int(round(num_images * held_share)) if method == "softmax" else 0
    if method == "softmax":
        if not 0 < held < num_images:
            raise InputError(f"the softmax refit holds out {held_share:g} of the images and needs "
                             f"some on both sides: {num_images} images give {held} held out",
                             arg="num_images")
        for name, v in (("steps", steps), ("batch_pixels", batch_pixels),
                        ("check_every", check_every)):
            if not isinstance(v, int) or v < 1:
                raise InputError(f"{name} must be a positive integer, got {v!r}", arg=name)
        if not (lr > 0 and temperature > 0):
            raise InputError(f"lr and temperature must be > 0, got {lr}, {temperature}",
                             arg="lr")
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
    pixels = {"fit": ([], []), "held": ([], [])}  # softmax: unit features (half) and row ids
    with torch.no_grad():
        for b in loader:
            b = {k: v.to(dev) for k, v in b.items() if isinstance(v, torch.Tensor)}
            feats = net(b["image"].float()).features.float()  # unit per pixel
            lab = feature_labels(nbv, b["surface_map"], b["occlusion_mask"],
                                 b["smpl_joints3d"][..., :3].float())
            ids = label_ids(lab.kernel_map, lab.orientation_map, lab.occluded_map, O)
            part = b["index"] >= num_images - held  # the held-out images (softmax only)
            s, c = id_sums(feats, torch.where(part[:, None, None], -1, ids), N * O)
            sums += s.sum(0).double()
            counts += c.sum(0).double()
            if method == "softmax":
                f = feats.permute(0, 2, 3, 1)
                for name, rows in (("fit", ~part), ("held", part)):
                    sel = (ids >= 0) & rows[:, None, None]
                    pixels[name][0].append(f[sel].half())
                    pixels[name][1].append(ids[sel])
            bar.update(b["image"].shape[0])
    bar.close()
    old = bank.rows().clone()
    seen = (counts > 0).cpu()
    mean = (sums / counts.clamp(min=1)[:, None]).float().cpu()
    new = torch.where(seen[:, None], F.normalize(mean, dim=1), old)
    extra = {}
    if method == "softmax":
        cat = {k: (torch.cat(v[0]), torch.cat(v[1])) for k, v in pixels.items()}
        del pixels
        new, extra = _fit_rows(new.to(dev), old.to(dev), seen.to(dev), *cat["fit"],
                               *cat["held"], steps, lr, temperature, batch_pixels, check_every,
                               seed, progress)
        new = new.cpu()
    stored = blob["bank"]["features"].dtype
    record = {"num_images": num_images, "seed": seed, "population": "train", "crop_size": crop,
              "occluder_prob": 0.0, "method": method, "rows_seen": int(seen.sum()),
              "rows": N * O,
              "median_cosine_old_new": (round(float((new * old).sum(1)[seen].median()), 4)
                                        if seen.any() else None),
              **extra, "seconds": round(time.perf_counter() - t0, 1)}
    blob["bank"] = {**blob["bank"], "features": new.reshape(N, O, D).to(stored)}
    blob["bank_refit"] = record
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, out)
    return record


def _top1(f: torch.Tensor, ids: torch.Tensor, rows: torch.Tensor, chunk: int = 65536) -> float:
    """Share of the pixels (features f [P, D], row ids [P]) whose best row is their own."""
    hit = 0
    for s in range(0, f.shape[0], chunk):
        hit += int(((f[s:s + chunk].float() @ rows.T).argmax(1) == ids[s:s + chunk]).sum())
    return hit / max(f.shape[0], 1)


def _fit_rows(mean, old, seen, f_fit, id_fit, f_held, id_held, steps, lr, temperature,
              batch_pixels, check_every, seed, progress):
    """The softmax refit (module doc): rows [R, D] and the record's entries."""
    from tqdm.auto import tqdm

    from ..errors import InputError

    if f_fit.shape[0] == 0 or f_held.shape[0] == 0:
        raise InputError("the softmax refit found no visible body pixel in the fitted or the "
                         "held-out images: use more images", arg="num_images")
    gen = torch.Generator(device=f_fit.device).manual_seed(int(seed))

    def rows_of(W):
        return torch.where(seen[:, None], F.normalize(W, dim=1), old)

    base = {"trained": _top1(f_held, id_held, old), "mean": _top1(f_held, id_held, mean)}
    best, best_step, kept = base["mean"], 0, mean.clone()
    W = mean.clone().requires_grad_(True)
    opt = torch.optim.Adam([W], lr=lr)
    checks = []
    for step in tqdm(range(1, steps + 1), desc="bank softmax fit", unit="step",
                     disable=not progress):
        j = torch.randint(0, f_fit.shape[0], (batch_pixels,), generator=gen,
                          device=f_fit.device)
        loss = F.cross_entropy(f_fit[j].float() @ rows_of(W).T / temperature, id_fit[j])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % check_every == 0 or step == steps:
            with torch.no_grad():
                rows = rows_of(W)
                h = _top1(f_held, id_held, rows)
            checks.append({"step": step, "loss": round(float(loss.detach()), 4),
                           "held_top1": round(h, 5)})
            if h > best:
                best, best_step, kept = h, step, rows.clone()
    return kept.detach(), {
        "softmax": {"steps": steps, "lr": lr, "temperature": temperature,
                    "batch_pixels": batch_pixels, "fit_pixels": int(f_fit.shape[0]),
                    "held_pixels": int(f_held.shape[0]), "kept_step": best_step,
                    "held_top1": {"trained": round(base["trained"], 5),
                                  "mean": round(base["mean"], 5), "kept": round(best, 5)},
                    "checks": checks}}
