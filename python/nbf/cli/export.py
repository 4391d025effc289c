"""``nbf export``: a training checkpoint's network and bank as the network file; with
``--refit-bank N``, the bank then re-estimated over N training images
(``nbf.train.bank_refit``; ``--refit-method mean`` or ``softmax``), which also takes a network
file in place of the checkpoint."""

from __future__ import annotations

import argparse
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    import torch

    from nbf.errors import InputError, check_device
    from nbf.train.checkpoint import export_pretrained

    if args.refit_method != "mean" and not args.refit_bank:
        raise InputError("refit_method needs --refit-bank N", arg="refit_method")
    if args.refit_steps < 1:
        raise InputError(f"refit_steps must be a positive integer, got {args.refit_steps}",
                         arg="refit_steps")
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
                         device, workers=args.workers, method=args.refit_method,
                         steps=args.refit_steps)
        print(f"bank re-estimated ({rec['method']}) over {rec['num_images']} training images of "
              f"data seed {rec['seed']}: {rec['rows_seen']} of {rec['rows']} rows seen, median "
              f"cosine to the trained rows {rec['median_cosine_old_new']}")
        if "softmax" in rec:
            h = rec["softmax"]["held_top1"]
            print(f"held-out top-1: trained rows {h['trained']:.4f}, mean rows {h['mean']:.4f}, "
                  f"kept rows {h['kept']:.4f} (step {rec['softmax']['kept_step']})")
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
    ex.add_argument("--refit-method", choices=("mean", "softmax"), default="mean",
                    help="mean: each row its pixels' mean feature (default); softmax: then "
                         "fitted so that each pixel's own row scores best (needs a GPU to be "
                         "quick: about 5 s a step on two CPU cores)")
    ex.add_argument("--refit-steps", type=int, default=300,
                    help="Adam steps of the softmax refit (default 300)")
    ex.add_argument("--device", default=None,
                    help="where the refit runs (default: cuda if available, else cpu)")
    ex.add_argument("--workers", type=int, default=2,
                    help="data workers of the refit (default 2)")
    ex.set_defaults(func=_run)
