"""``nbf fit``: fit 3D bodies to images, a folder or a video; and the fit options that
``nbf eval`` shares (``--fit-schedule``'s names, ``--fit-option``, ``--gmm``)."""

from __future__ import annotations

import argparse
import sys

# nbf.fit.FIT_SCHEDULES' names, spelt out so `nbf --help` imports no torch (a test checks them)
FIT_SCHEDULES = ("release", "transl")
# nbf.infer_people's KEYPOINT_SOURCES / START_MODES, spelt out so `nbf --help` imports no torch
FIT_KEYPOINTS = ("auto", "none", "mediapipe")
FIT_STARTS = ("regression", "lift")


def _run(args: argparse.Namespace) -> int:
    """Exit 0 when every image was fitted, 1 when some were skipped, 2 when none could be
    (the message says why)."""
    from nbf.inference.images import fit_paths

    done, skipped = fit_paths(args.input, args.out, args.checkpoint, args.boxes, args.device,
                              args.batch_size, args.steps_scale, args.focal,
                              show_progress=not args.quiet,
                              log=lambda m: print(m, file=sys.stderr),
                              schedule=args.fit_schedule, options=args.fit_option,
                              gmm=args.gmm, keypoints=args.keypoints, start=args.start,
                              every=args.every, max_frames=args.max_frames)
    print(f"fitted {done} image(s) into {args.out}" +
          (f"; skipped {skipped} (see above)" if skipped else ""))
    if done == 0:
        return 2
    return 1 if skipped else 0


def _fit_option(text: str):
    from nbf.fit import parse_fit_option

    try:
        return parse_fit_option(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_fit_options(parser) -> None:
    """``--fit-option KEY=VALUE`` (repeatable) and ``--gmm FILE.pkl``: nbf fit's and nbf eval's."""
    parser.add_argument("--fit-option", type=_fit_option, action="append", default=[],
                        metavar="KEY=VALUE",
                        help="set a scalar field of nbf.fit.FitConfig, e.g. "
                             "anchor_orient_weight=0.1 or flip_check=false (repeatable)")
    parser.add_argument("--gmm", default=None, metavar="FILE.pkl",
                        help="an SMPLify-format GMM pose prior (gmm_08.pkl: means, covars, "
                             "weights) added to the fit with weight gmm_weight (--fit-option)")


def add_parser(subparsers) -> None:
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
    add_fit_options(fit)
    fit.add_argument("--focal", type=float, default=None,
                     help="the image's focal length in pixels (default: a virtual camera, "
                          "f = 5000 at the 320 px crop)")
    _add_people_options(fit)
    fit.add_argument("--quiet", action="store_true", help="no progress bar")
    fit.set_defaults(func=_run)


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
