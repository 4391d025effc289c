"""``nbf train``: the feature network, bank and regression head; ``--resume`` continues."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    import dataclasses

    import torch.distributed as dist

    from nbf.train import TrainConfig, load_config, train

    cfg = _train_config(args, load_config, TrainConfig)
    if args.time_budget is not None:
        cfg = dataclasses.replace(cfg, time_budget_s=args.time_budget)
    if args.init:
        cfg = dataclasses.replace(cfg, init=args.init)
    if args.backbone_weights:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(
            cfg.model, backbone_weights=args.backbone_weights))
    try:
        trainer = train(cfg, args.out, resume=args.resume, show_progress=not args.quiet,
                        stop_after_s=args.stop_after)
        if trainer.stop.signal and trainer.step < trainer.config.steps:
            if trainer.rank == 0:
                again = "nbf" if trainer.world == 1 else \
                    f"torchrun --nproc_per_node {trainer.world} -m nbf"
                print(f"nbf train: {trainer.stop.signal}: stopped at step {trainer.step} of "
                      f"{trainer.config.steps}, saved {Path(args.out) / 'last.ckpt'}; continue "
                      f"with: {again} train --out {args.out} --resume", file=sys.stderr)
            return 130
        if trainer.rank == 0:
            more = trainer.step < trainer.config.steps
            print(f"trained to step {trainer.step} of {trainer.config.steps}: {args.out}"
                  + (" (continue with --resume)" if more else ""))
    finally:
        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()
    return 0


def _train_config(args, load_config, default):
    """The run's TrainConfig: --config, else OUT/config.json for --resume, else the defaults;
    every file the run needs checked before any work."""
    from nbf.errors import InputError, check_network_file, check_output_folder

    check_output_folder(args.out, "--out")
    out = Path(args.out)
    if args.resume and not (out / "last.ckpt").is_file():
        raise InputError(f"--resume: {out / 'last.ckpt'} does not exist, nothing to resume "
                         "(leave out --resume to start afresh)")
    if args.config:
        cfg = load_config(args.config)
    elif args.resume:
        if not (out / "config.json").is_file():
            raise InputError(f"--resume: {out / 'config.json'} does not exist; pass the "
                             "run's --config")
        cfg = load_config(out / "config.json")
    else:
        cfg = default()
    if args.time_budget is not None and args.time_budget < 0:
        raise InputError(f"--time-budget must be >= 0 seconds, got {args.time_budget}")
    if args.stop_after is not None and not args.stop_after > 0:
        raise InputError(f"--stop-after must be > 0 seconds, got {args.stop_after}")
    init = args.init or (None if args.resume else cfg.init)
    if init and init != "shipped":
        check_network_file(init, "--init" if args.init else "init")
    weights = args.backbone_weights or cfg.model.backbone_weights
    if weights and not Path(weights).is_file():
        raise InputError(f"--backbone-weights {weights} does not exist")
    return cfg


def add_parser(subparsers) -> None:
    tr = subparsers.add_parser(
        "train", help="train the feature network, bank and regression head "
                      "(several GPUs: torchrun --nproc_per_node N -m nbf train ...)")
    tr.add_argument("--config", default=None,
                    help="a .toml or .json file of nbf.train.TrainConfig fields (default: defaults)")
    tr.add_argument("--out", default="nbf_train", help="output folder (default nbf_train)")
    tr.add_argument("--resume", action="store_true",
                    help="continue from OUT/last.ckpt (with OUT/config.json unless --config "
                         "is given); SIGINT / SIGTERM (Ctrl-C) save one at the next step")
    tr.add_argument("--backbone-weights", default=None,
                    help="torchvision-format ResNet state dict (e.g. ImageNet weights) for the backbone")
    tr.add_argument("--init", default=None, metavar="FILE",
                    help="start from a pretrained network file (export_pretrained; 'shipped': "
                         "the package's own) to fine-tune it: network and bank from the file, "
                         "optimiser and schedule afresh (overrides the config's init)")
    tr.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                    help="wall-clock limit of this run: the steps shrink to what fits, so the "
                         "schedule still ends; summed over --resume's (overrides the "
                         "config's time_budget_s)")
    tr.add_argument("--stop-after", type=float, default=None, metavar="SECONDS",
                    help="end this invocation after SECONDS with a checkpoint, the schedule "
                         "unchanged: a chunk of a longer run that --resume continues")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_run)
