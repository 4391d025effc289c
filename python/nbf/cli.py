"""The ``nbf`` command line.

Each command group registers itself with one ``add_<group>_parser(subparsers)`` function and
stores its handler in ``func``; adding ``nbf demo`` / ``nbf fit`` / ``nbf train`` means adding
such a function and one line in :func:`build_parser`. Heavy imports happen inside handlers
so that ``nbf --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional


def _cmd_data_synth(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from nbf.data.synth import SynthConfig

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

    cfg = load_config(args.config) if args.config else TrainConfig()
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
        if trainer.rank == 0:
            more = trainer.step < trainer.config.steps
            print(f"trained to step {trainer.step} of {trainer.config.steps}: {args.out}"
                  + (" (continue with --resume)" if more else ""))
    finally:
        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()
    return 0


def add_train_parser(subparsers) -> None:
    tr = subparsers.add_parser(
        "train", help="train the feature network, bank and regression head "
                      "(several GPUs: torchrun --nproc_per_node N -m nbf train ...)")
    tr.add_argument("--config", default=None,
                    help="a .toml or .json file of nbf.train.TrainConfig fields (default: defaults)")
    tr.add_argument("--out", default="nbf_train", help="output folder (default nbf_train)")
    tr.add_argument("--resume", action="store_true", help="continue from OUT/last.ckpt")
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
    fit.add_argument("input", help="an image file or a folder of images")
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
    fit.add_argument("--quiet", action="store_true", help="no progress bar")
    fit.set_defaults(func=_cmd_fit)


def _cmd_eval(args: argparse.Namespace) -> int:
    from nbf.eval.command import eval_command

    return eval_command(args)


# nbf.eval.runner's SETTINGS / SEARCHES / ABLATIONS, spelt out so `nbf --help` imports no torch
# (tests/test_eval_runner.py checks they agree)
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
    parser = argparse.ArgumentParser(
        prog="nbf", description="3D-aware Neural Body Fitting (3DNBF) tools")
    sub = parser.add_subparsers(dest="command", required=True)
    add_data_parser(sub)
    add_demo_parser(sub)
    add_fit_parser(sub)
    add_train_parser(sub)
    add_eval_parser(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for reports that quote it
    try:
        return int(args.func(args) or 0)
    except Exception as err:  # a clean one-line message for expected input errors
        from nbf.data.errors import DataFormatError
        from nbf.infer import InputError
        from nbf.train.checkpoint import CheckpointError
        if isinstance(err, (DataFormatError, FileNotFoundError, CheckpointError, InputError)):
            print(f"nbf: error: {err}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
