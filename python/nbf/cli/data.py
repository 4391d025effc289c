"""``nbf data synth`` and ``nbf data preview``: write a synthetic dataset, look at one."""

from __future__ import annotations

import argparse


def _synth(args: argparse.Namespace) -> int:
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


def _preview(args: argparse.Namespace) -> int:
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


def add_parser(subparsers) -> None:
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
    synth.set_defaults(func=_synth)

    prev = sub.add_parser("preview", help="contact sheet of an annotation file's crops")
    prev.add_argument("annotations", help="annotation file")
    prev.add_argument("--format", choices=sorted(_LOADERS), default="spin")
    prev.add_argument("--out", default="preview.png")
    prev.add_argument("--count", type=int, default=16)
    prev.add_argument("--crop-size", type=int, default=320)
    prev.set_defaults(func=_preview)
