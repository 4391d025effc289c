"""``nbf export``: a training checkpoint's network and bank as the network file; with
``--refit-bank N``, the bank then re-estimated over N training images
(``nbf.train.bank_refit``), which also takes a network file in place of the checkpoint."""

from __future__ import annotations

import argparse
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    import torch

    from nbf.errors import InputError, check_device
    from nbf.train.checkpoint import export_pretrained

    if args.refit_bank is not None and args.refit_bank < 1:
        raise InputError(f"refit_bank must be a positive number of images, got {args.refit_bank}",
                         arg="refit_bank")
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.refit_bank:
        check_device(device)  # before anything is written
    src = Path(args.checkpoint)
    network_in = False  # a torch zip (what export_pretrained writes), not a training checkpoint
    if args.refit_bank and src.is_file():
        with src.open("rb") as f:
            network_in = f.read(2) == b"PK"
    if network_in:  # its bank re-estimated, its tensors kept as stored
        out = Path(args.out)
    else:
        out = export_pretrained(src, args.out, getattr(torch, args.dtype))
    if args.refit_bank:
        from nbf.train.bank_refit import refit_bank

        rec = refit_bank(src if network_in else out, out, args.refit_bank, args.refit_seed,
                         device, workers=args.workers)
        print(f"bank re-estimated over {rec['num_images']} training images of data seed "
              f"{rec['seed']}: {rec['rows_seen']} of {rec['rows']} rows seen, median cosine "
              f"to the trained rows {rec['median_cosine_old_new']}")
    print(f"wrote {out}: the network file nbf fit, nbf demo and nbf eval take as --checkpoint")
    return 0


def add_parser(subparsers) -> None:
    ex = subparsers.add_parser(
        "export", help="write a training checkpoint's network and bank as the network file "
                       "--checkpoint takes")
    ex.add_argument("checkpoint", help="a training checkpoint (nbf train's OUT/last.ckpt); with "
                                       "--refit-bank also a network file (its tensors kept as "
                                       "stored)")
    ex.add_argument("out", help="the network file to write (e.g. net.pt)")
    ex.add_argument("--dtype", choices=("bfloat16", "float16", "float32"), default="bfloat16",
                    help="storage type of the floating tensors (default bfloat16)")
    ex.add_argument("--refit-bank", type=int, metavar="N",
                    help="then re-estimate the feature bank over N synthetic training images "
                         "with the network fixed (e.g. 4096)")
    ex.add_argument("--refit-seed", type=int,
                    help="data seed of those images (default: the training data seed + 900000)")
    ex.add_argument("--device", default=None,
                    help="where the refit runs (default: cuda if available, else cpu)")
    ex.add_argument("--workers", type=int, default=2,
                    help="data workers of the refit (default 2)")
    ex.set_defaults(func=_run)
