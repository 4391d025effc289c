"""``nbf export``: a training checkpoint's network and bank as the network file."""

from __future__ import annotations

import argparse


def _run(args: argparse.Namespace) -> int:
    import torch

    from nbf.train.checkpoint import export_pretrained

    out = export_pretrained(args.checkpoint, args.out, getattr(torch, args.dtype))
    print(f"wrote {out}: the network file nbf fit, nbf demo and nbf eval take as --checkpoint")
    return 0


def add_parser(subparsers) -> None:
    ex = subparsers.add_parser(
        "export", help="write a training checkpoint's network and bank as the network file "
                       "--checkpoint takes")
    ex.add_argument("checkpoint", help="a training checkpoint (nbf train's OUT/last.ckpt)")
    ex.add_argument("out", help="the network file to write (e.g. net.pt)")
    ex.add_argument("--dtype", choices=("bfloat16", "float16", "float32"), default="bfloat16",
                    help="storage type of the floating tensors (default bfloat16)")
    ex.set_defaults(func=_run)
