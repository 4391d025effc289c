"""Grow a trained network file into ``NetConfig.decoder_context`` for ``nbf train --init``.

The new modules (``unet.attend.*``: each decoder stage's cross-attention to the context
tokens) start from PyTorch's init with their output projections at zero, so the grown network
computes exactly what the file's did (checked here on a random crop); every other tensor, the
bank and the NBV settings are copied. The written file has the pretrained format, its
``net_config`` with ``decoder_context = true``, so a training config with the same ``[model]``
plus ``decoder_context = true`` passes ``--init``'s architecture check.

    PYTHONPATH=python:. python experiments/grow_decoder_context.py --out runs/grown.pt \
        [--weights python/nbf/model/assets/nbf_net.pt]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from nbf.model import NBFNet
from nbf.model.net import PRETRAINED_PATH, net_config_from_dict, read_pretrained


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=str(PRETRAINED_PATH))
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0, help="init of the new modules")
    args = p.parse_args()
    blob = read_pretrained(args.weights)  # float32 tensors
    raw = torch.load(args.weights, map_location="cpu", weights_only=True)
    dtype = next(v.dtype for v in raw["net"].values() if v.is_floating_point())
    old = NBFNet(net_config_from_dict(blob["net_config"]))
    old.load_state_dict(blob["net"], strict=True)
    cfg = dataclasses.replace(old.config, decoder_context=True)
    torch.manual_seed(args.seed)
    new = NBFNet(cfg)
    missing, unexpected = new.load_state_dict(blob["net"], strict=False)
    if unexpected or not all(k.startswith("unet.attend.") for k in missing):
        raise SystemExit(f"not a network this option grows: missing {missing[:4]}, "
                         f"unexpected {unexpected[:4]}")
    x = torch.randn(1, 3, 320, 320)
    old.eval(), new.eval()
    with torch.no_grad():
        diff = (new(x).features - old(x).features).abs().max().item()
    if diff != 0.0:
        raise SystemExit(f"grown network differs from the file's by {diff}")
    net_config = {**blob["net_config"], "decoder_context": True}
    train_config = dict(raw.get("train_config", {}))
    if train_config:
        train_config["model"] = {**train_config.get("model", {}), "decoder_context": True}
    cast = lambda sd: {k: v.to(dtype) if v.is_floating_point() else v for k, v in sd.items()}  # noqa
    out = {**raw, "net_config": net_config, "net": cast(new.state_dict()),
           "train_config": train_config}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, args.out)
    added = sum(v.numel() for k, v in new.state_dict().items() if k in missing)
    print(f"{args.out}: {len(missing)} new tensors ({added / 1e6:.2f} M values), "
          f"{Path(args.out).stat().st_size / 1e6:.1f} MB; features equal to the file's "
          f"(max |diff| {diff})")


if __name__ == "__main__":
    main()
