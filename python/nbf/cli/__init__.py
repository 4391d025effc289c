"""The ``nbf`` command line.

Each command group registers itself with one ``add_<group>_parser(subparsers)`` function and
stores its handler in ``func``; adding ``nbf demo`` / ``nbf fit`` / ``nbf train`` means adding
such a function and one line in :func:`build_parser`. Heavy imports happen inside handlers
so that ``nbf --help`` stays fast.

Errors. A user's mistake raises one of ``nbf.errors``' exceptions (or a FileNotFoundError);
:func:`main` prints it as one line, ``nbf <command>: <what is wrong and how to fix it>``, and
returns 2, as it does for a usage error argparse finds. Where the exception names the Python
parameter at fault (``err.arg``), the line names the command's flag instead. Any other
exception is a bug and keeps its traceback. Ctrl-C prints one line and returns 130.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import List, Optional

# the Python parameter names (nbf.errors.NBFError.arg) whose flag has another name
_ARG_TO_DEST = {"schedule": "fit_schedule", "options": "fit_option", "out_dir": "out"}


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors on one line (``nbf fit: ...``), exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {_one_line(message)} (see {self.prog} --help)\n")


class _Version(argparse.Action):
    """``nbf --version``: the package's version and the renderer's build, then exit."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="print nbf's version and the renderer's build, then exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        import nbf
        import nbf_ext

        if not nbf_ext.has_extension():
            build = "pure-PyTorch reference only (the compiled kernels did not load)"
        elif nbf_ext.has_cuda_kernels():
            build = "CPU and CUDA kernels"
        else:
            build = "CPU kernels (built without CUDA)"
        print(f"nbf {nbf.__version__}; renderer: {build}")
        parser.exit(0)


def _cmd_data_synth(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from nbf.data.synth import SynthConfig
    from nbf.errors import InputError, check_output_folder

    for flag, v, low in (("--num", args.num, 1), ("--shard-size", args.shard_size, 1),
                         ("--workers", args.workers, 0), ("--preview", args.preview, 0)):
        if v < low:
            raise InputError(f"{flag} must be >= {low}, got {v}")
    check_output_folder(args.shards or args.out, "--shards" if args.shards else "--out")

    cfg = replace(SynthConfig(), seed=args.seed, population=args.population,
                  crop_size=args.crop_size, occluder_prob=args.occluder_prob,
                  background_dir=args.background_dir)
    if args.shards:
        from nbf.data.shards import write_shards

        index = write_shards(args.shards, args.num, cfg, shard_size=args.shard_size,
                             workers=args.workers, show_progress=not args.quiet)
        print(f"wrote {args.num} samples in shards: {index}")
        return 0
    from nbf.data.export import PREVIEW_FILE, write_synthetic_dataset

    ann = write_synthetic_dataset(args.out, args.num, args.seed, cfg, workers=args.workers,
                                  preview_count=args.preview, show_progress=not args.quiet)
    print(f"wrote {args.num} samples: {ann}")
    if args.preview:
        print(f"preview: {ann.parent / PREVIEW_FILE}")
    return 0


def _cmd_data_preview(args: argparse.Namespace) -> int:
    import cv2

    from nbf.data import BodyDataset, PipelineConfig, denormalize_image
    from nbf.data.preview import contact_sheet

    loader = _LOADERS[args.format]
    table = loader(args.annotations)
    ds = BodyDataset(table, PipelineConfig(crop_size=args.crop_size))
    n = min(args.count, len(ds))
    samples = [ds[i] for i in range(n)]
    sheet = contact_sheet([denormalize_image(s["image"].numpy()) for s in samples],
                          [s["keypoints2d"].numpy() for s in samples])
    cv2.imwrite(args.out, sheet)
    print(f"{len(table)} samples in {args.annotations}; preview of {n}: {args.out}")
    return 0


def _load(name: str):
    def call(path):
        import nbf.data as d
        return getattr(d, name)(path)
    return call


_LOADERS = {"spin": _load("load_spin_npz"), "humandata": _load("load_humandata_npz"),
            "3dpw": _load("load_3dpw_pkl"), "3doh50k": _load("load_3doh50k_json")}


def add_data_parser(subparsers) -> None:
    data = subparsers.add_parser("data", help="datasets: synthesize, inspect")
    sub = data.add_subparsers(dest="data_command", required=True)

    synth = sub.add_parser("synth", help="render a synthetic people dataset (SPIN-style npz, "
                                          "or memory-mappable shards for training)")
    where = synth.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", help="output folder: JPEG/PNG files + annotations.npz")
    where.add_argument("--shards", metavar="DIR",
                       help="output folder: uint8 .npy shards + index.json, read by "
                            "nbf.data.ShardDataset; rerun to resume an interrupted write")
    synth.add_argument("--shard-size", type=int, default=1000,
                       help="samples per shard (default 1000)")
    synth.add_argument("--num", type=int, required=True, help="number of samples")
    synth.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    synth.add_argument("--population", default="train", choices=("train", "test", "template"),
                       help="people to render: train / test (not the template; disjoint "
                       "bodies; test also draws the test texture families) or template (the "
                       "body model itself) (default train)")
    synth.add_argument("--crop-size", type=int, default=320, help="image side (default 320)")
    synth.add_argument("--occluder-prob", type=float, default=0.25,
                       help="probability of random occluders per image (default 0.25)")
    synth.add_argument("--background-dir", default=None,
                       help="folder of background images (e.g. DTD's images/); default: "
                            "procedural textures")
    synth.add_argument("--workers", type=int, default=0, help="worker processes (default 0)")
    synth.add_argument("--preview", type=int, default=16,
                       help="samples in preview.png (0: none; default 16)")
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(func=_cmd_data_synth)

    prev = sub.add_parser("preview", help="contact sheet of an annotation file's crops")
    prev.add_argument("annotations", help="annotation file")
    prev.add_argument("--format", choices=sorted(_LOADERS), default="spin")
    prev.add_argument("--out", default="preview.png")
    prev.add_argument("--count", type=int, default=16)
    prev.add_argument("--crop-size", type=int, default=320)
    prev.set_defaults(func=_cmd_data_preview)


def _cmd_demo(args: argparse.Namespace) -> int:
    from nbf.demo import run_demo

    run_demo(args.out, checkpoint=args.checkpoint, steps_scale=args.steps_scale,
             num=args.num, device=args.device)
    return 0


def add_demo_parser(subparsers) -> None:
    demo = subparsers.add_parser(
        "demo", help="regression + fitting on shipped held-out people, with their errors")
    demo.add_argument("--out", default="nbf_demo", help="output folder (default nbf_demo)")
    demo.add_argument("--checkpoint", default=None,
                      help="network file (export_pretrained); default: the shipped network, "
                           "or, when none is shipped, the fitter alone on oracle features")
    demo.add_argument("--steps-scale", type=float, default=None,
                      help="multiply the fitting steps (default: 0.5 on the CPU for a fast demo, "
                           "1 on a GPU: the release's 40 + 80)")
    demo.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    demo.add_argument("--num", type=int, default=None,
                      help="only the first NUM shipped samples (default: all 4)")
    demo.set_defaults(func=_cmd_demo)


def _cmd_train(args: argparse.Namespace) -> int:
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


def add_train_parser(subparsers) -> None:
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
    tr.set_defaults(func=_cmd_train)


def _cmd_export(args: argparse.Namespace) -> int:
    import torch

    from nbf.train.checkpoint import export_pretrained

    out = export_pretrained(args.checkpoint, args.out, getattr(torch, args.dtype))
    print(f"wrote {out}: the network file nbf fit, nbf demo and nbf eval take as --checkpoint")
    return 0


def add_export_parser(subparsers) -> None:
    ex = subparsers.add_parser(
        "export", help="write a training checkpoint's network and bank as the network file "
                       "--checkpoint takes")
    ex.add_argument("checkpoint", help="a training checkpoint (nbf train's OUT/last.ckpt)")
    ex.add_argument("out", help="the network file to write (e.g. net.pt)")
    ex.add_argument("--dtype", choices=("bfloat16", "float16", "float32"), default="bfloat16",
                    help="storage type of the floating tensors (default bfloat16)")
    ex.set_defaults(func=_cmd_export)


# nbf.fit.FIT_SCHEDULES' names, spelt out so `nbf --help` imports no torch (a test checks them)
FIT_SCHEDULES = ("release", "transl")


def _cmd_fit(args: argparse.Namespace) -> int:
    from nbf.infer import main_fit

    return main_fit(args)


def _fit_option(text: str):
    from nbf.fit import parse_fit_option

    try:
        return parse_fit_option(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _add_fit_option(parser) -> None:
    parser.add_argument("--fit-option", type=_fit_option, action="append", default=[],
                        metavar="KEY=VALUE",
                        help="set a scalar field of nbf.fit.FitConfig, e.g. "
                             "anchor_orient_weight=0.1 or flip_check=false (repeatable)")
    parser.add_argument("--gmm", default=None, metavar="FILE.pkl",
                        help="an SMPLify-format GMM pose prior (gmm_08.pkl: means, covars, "
                             "weights) added to the fit with weight gmm_weight (--fit-option)")


def add_fit_parser(subparsers) -> None:
    fit = subparsers.add_parser(
        "fit", help="fit 3D bodies to images (regression init, then analysis-by-synthesis)")
    fit.add_argument("input", help="an image file, a folder of images or a video")
    fit.add_argument("--out", required=True, help="output folder: NAME.json + NAME.png per crop")
    fit.add_argument("--boxes", default=None,
                     help="JSON {image file name: [x0, y0, x1, y1] or a list of boxes} in image "
                          "pixels (default: the whole image is the crop)")
    fit.add_argument("--checkpoint", default=None,
                     help="network file (export_pretrained); default: the shipped network")
    fit.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    fit.add_argument("--batch-size", type=int, default=2, help="crops per batch (default 2)")
    fit.add_argument("--steps-scale", type=float, default=1.0,
                     help="multiply every fitting stage's steps (default 1: 40 + 80)")
    fit.add_argument("--fit-schedule", choices=FIT_SCHEDULES, default="release",
                     help="release: translation frozen in stage 2 (default); transl: free in "
                          "both stages (nbf.fit.TRANSL_STAGES)")
    _add_fit_option(fit)
    fit.add_argument("--focal", type=float, default=None,
                     help="the image's focal length in pixels (default: a virtual camera, "
                          "f = 5000 at the 320 px crop)")
    _add_people_options(fit)
    fit.add_argument("--quiet", action="store_true", help="no progress bar")
    fit.set_defaults(func=_cmd_fit)


# nbf.infer_people's KEYPOINT_SOURCES / START_MODES, spelt out so `nbf --help` imports no torch
FIT_KEYPOINTS = ("auto", "none", "mediapipe")
FIT_STARTS = ("regression", "lift")


def _add_people_options(parser) -> None:
    parser.add_argument("--keypoints", choices=FIT_KEYPOINTS, default="auto",
                        help="find every person and fit each with 2D keypoints: mediapipe "
                             "(pip install \"nbf[real]\"), none, or auto (default: mediapipe "
                             "when installed; ignored with --boxes)")
    parser.add_argument("--start", choices=FIT_STARTS, default=None,
                        help="where a detected person's fit starts: the body lifted to the "
                             "detector's 3D landmarks (default lift) or the network's "
                             "regression")
    parser.add_argument("--every", type=int, default=1, metavar="N",
                        help="video: fit every N-th frame (default 1)")
    parser.add_argument("--max-frames", type=int, default=None, metavar="N",
                        help="video: stop after N fitted frames (default: all)")


def _cmd_eval(args: argparse.Namespace) -> int:
    from nbf.eval.command import eval_command

    return eval_command(args)


# nbf.eval.runner's SETTINGS / SEARCHES / ABLATIONS, spelt out so `nbf --help` imports no torch
# (tests/eval/test_eval_runner.py checks they agree)
EVAL_SETTINGS = ("clean", "random", "advocc40", "advocc80")
EVAL_SEARCHES = ("regression", "fit")
EVAL_ABLATIONS = ("init", "plain")


def add_eval_parser(subparsers) -> None:
    ev = subparsers.add_parser(
        "eval", help="MPJPE / PA-MPJPE / PCKh of regression and fitting under occlusion "
                     "(several GPUs: torchrun --nproc_per_node N -m nbf eval ...)")
    ev.add_argument("--checkpoint", action="append", metavar="[NAME=]FILE",
                    help="pretrained network file (default: the shipped one); repeat as "
                         "NAME=FILE to compare other models (the first is the reference)")
    ev.add_argument("--data", default="synth:test",
                    help="synth:POPULATION (default synth:test) or an mmhuman3d / SPIN .npz")
    ev.add_argument("--protocol", nargs="+", choices=EVAL_SETTINGS, default=["clean"],
                    help="occlusion settings, one column group each (default clean)")
    # under torchrun, --num is ambiguous with torchrun's own --numa-binding: use --num-images
    ev.add_argument("--num", "--num-images", dest="num", type=int, default=None,
                    help="images (synthetic default 500; a table: all rows)")
    ev.add_argument("--seed", type=int, default=1000,
                    help="synthetic people and AdvOcc texture seed (default 1000)")
    ev.add_argument("--batch-size", type=int, default=16, help="images per batch (default 16)")
    ev.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    ev.add_argument("--search", choices=EVAL_SEARCHES, default="regression",
                    help="how the AdvOcc position is found (default regression, as the release)")
    ev.add_argument("--search-chunk", type=int, default=64,
                    help="AdvOcc positions per forward pass (default 64)")
    ev.add_argument("--ablation", nargs="*", choices=EVAL_ABLATIONS, default=[],
                    help="init: regression only; plain: also fit with the plain likelihood")
    ev.add_argument("--baseline", action="store_true",
                    help="add the methods 'constant' (the mean training skeleton, the MPJPE "
                         "to beat) and 'constant_pose' (the mean pose, the PA-MPJPE to beat), "
                         "one skeleton of synthetic train people for every image")
    ev.add_argument("--keypoints", default="none", metavar="none|mediapipe|FILE.npz",
                    help="mediapipe: also fit with 2D keypoints detected on each crop (method "
                         "fit_kp, and fit_kp_lift from the body lifted to its 3D landmarks; "
                         "pip install \"nbf[real]\"); FILE.npz: the same with the detections "
                         "read from a file made for this draw by "
                         "nbf.eval.keypoints.write_keypoint_file (no mediapipe needed)")
    ev.add_argument("--metric-protocol", choices=("standard", "release"), default="standard")
    ev.add_argument("--textures", default=None, metavar="DTD_ROOT",
                    help="AdvOcc / occluder textures from DTD's test categories "
                         "(default: the procedural test families)")
    ev.add_argument("--crop-size", type=int, default=320, help="crop side (default 320)")
    ev.add_argument("--fit-steps", default=None, metavar="N1,N2",
                    help="fitter stage lengths (default the release's 40,80)")
    ev.add_argument("--fit-schedule", choices=FIT_SCHEDULES, default="release",
                    help="release: translation frozen in stage 2 (default); transl: free in "
                         "both stages (nbf.fit.TRANSL_STAGES)")
    _add_fit_option(ev)
    ev.add_argument("--workers", type=int, default=0, help="data loader workers (default 0)")
    ev.add_argument("--quiet", action="store_true", help="no progress bars")
    ev.add_argument("--out", required=True, help="output folder")
    ev.set_defaults(func=_cmd_eval)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nbf", description="3D-aware Neural Body Fitting (3DNBF) tools")
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True)
    add_data_parser(sub)
    add_demo_parser(sub)
    add_fit_parser(sub)
    add_train_parser(sub)
    add_eval_parser(sub)
    add_export_parser(sub)
    return parser


def _one_line(text: str) -> str:
    return re.sub(r"\s*\n\s*", " ", str(text).strip())


def _subparser(parser: argparse.ArgumentParser, args) -> argparse.ArgumentParser:
    """The (sub)parser of the command ``args`` ran, e.g. ``nbf data synth``'s."""
    for dest in ("command", "data_command"):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        name = getattr(args, dest, None)
        if not subs or name not in subs[0].choices:
            break
        parser = subs[0].choices[name]
    return parser


def user_message(err: BaseException, parser: argparse.ArgumentParser) -> str:
    """``err`` on one line, the parameter it names (``err.arg``) replaced by the flag that
    sets it in ``parser``'s command."""
    text = _one_line(err)
    arg = getattr(err, "arg", None)
    if arg and text.startswith(arg) and text[len(arg):len(arg) + 1] in (" ", ":"):
        dest = _ARG_TO_DEST.get(arg, arg)
        for a in parser._actions:
            longs = [o for o in a.option_strings if o.startswith("--")]
            if a.dest == dest and longs:
                return longs[0] + text[len(arg):]
    return text


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for reports that quote it
    command = _subparser(parser, args)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"{command.prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        from nbf.errors import NBFError

        if isinstance(err, (NBFError, FileNotFoundError)):  # the user's mistake, not a bug
            print(f"{command.prog}: {user_message(err, command)}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
