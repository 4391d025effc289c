"""``nbf eval``: MPJPE / PA-MPJPE / PCKh of regression and fitting under occlusion; the
evaluation itself is :func:`nbf.eval.evaluation.evaluate`, given :func:`eval_options`."""

from __future__ import annotations

import argparse

from .fit import FIT_SCHEDULES, add_fit_options

# nbf.eval.runner's SETTINGS / SEARCHES / ABLATIONS, spelt out so `nbf --help` imports no torch
# (tests/eval/test_eval_runner.py checks they agree)
EVAL_SETTINGS = ("clean", "random", "advocc40", "advocc80")
EVAL_SEARCHES = ("regression", "fit")
EVAL_ABLATIONS = ("init", "plain")


def eval_options(args: argparse.Namespace):
    """The ``nbf.eval.evaluation.EvalOptions`` of parsed ``nbf eval`` arguments."""
    from nbf.eval.evaluation import EvalOptions

    return EvalOptions(
        out=args.out, checkpoint=tuple(args.checkpoint or ()), data=args.data,
        protocol=tuple(args.protocol), num=args.num, seed=args.seed, batch_size=args.batch_size,
        device=args.device, search=args.search, search_chunk=args.search_chunk,
        ablation=tuple(args.ablation or ()), baseline=args.baseline, keypoints=args.keypoints,
        metric_protocol=args.metric_protocol, textures=args.textures, crop_size=args.crop_size,
        fit_steps=args.fit_steps, fit_schedule=args.fit_schedule,
        fit_option=tuple(args.fit_option), gmm=args.gmm, workers=args.workers,
        show_progress=not args.quiet, argv=tuple(getattr(args, "argv", ())))


def _run(args: argparse.Namespace) -> int:
    from nbf.eval.evaluation import evaluate
    from nbf.eval.report import markdown_table

    done = evaluate(eval_options(args))
    if done is None:  # not rank 0: rank 0 writes and prints
        return 0
    results, paths = done
    print("\n".join(markdown_table(results)))
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def add_parser(subparsers) -> None:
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
    add_fit_options(ev)
    ev.add_argument("--workers", type=int, default=0, help="data loader workers (default 0)")
    ev.add_argument("--quiet", action="store_true", help="no progress bars")
    ev.add_argument("--out", required=True, help="output folder")
    ev.set_defaults(func=_run)
