"""``nbf demo``: regression and fitting on the shipped held-out people."""

from __future__ import annotations

import argparse


def _run(args: argparse.Namespace) -> int:
    from nbf.inference.demo import run_demo

    view = None if args.painted_view is None else args.painted_view == "on"
    run_demo(args.out, checkpoint=args.checkpoint, steps_scale=args.steps_scale,
             num=args.num, device=args.device, painted_view=view)
    return 0


def add_parser(subparsers) -> None:
    demo = subparsers.add_parser(
        "demo", help="regression + fitting on shipped held-out people, with their errors")
    demo.add_argument("--out", default="nbf_demo", help="output folder (default nbf_demo)")
    demo.add_argument("--checkpoint", default=None,
                      help="network file (export_pretrained); default: the shipped network, "
                           "or, when none is shipped, the fitter alone on oracle features")
    demo.add_argument("--steps-scale", type=float, default=None,
                      help="multiply the fitting steps (default: 0.5 with a network on the CPU, "
                           "for a fast demo; else 1: the release's 40 + 80)")
    demo.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    demo.add_argument("--painted-view", choices=("on", "off"), default=None,
                      help="the fit's painted-view search (FitConfig.fill_view; default: off "
                           "on the CPU for a fast demo, on on a GPU)")
    demo.add_argument("--num", type=int, default=None,
                      help="only the first NUM shipped samples (default: all 4)")
    demo.set_defaults(func=_run)
