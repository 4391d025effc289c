"""``nbf eval`` from parsed arguments: models, data, run, outputs (rank 0 writes)."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import time
from dataclasses import replace
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import torch

from ..errors import (InputError, check_crop_size, check_device, check_network_file,
                      check_output_folder)
from ..loading import load_gmm
from .runner import EvalConfig, EvalModel, dist_info, run_evaluation, synth_data, table_data

DEFAULT_MODEL_NAME = "main"


def parse_checkpoints(entries: Optional[Sequence[str]]) -> List[Tuple[str, Optional[str]]]:
    """``FILE`` or ``NAME=FILE`` entries → [(name, path)]; none: the shipped network. The
    first entry is the reference model (named "main" unless named)."""
    if not entries:
        return [(DEFAULT_MODEL_NAME, None)]
    out = []
    for k, e in enumerate(entries):
        name, sep, path = e.partition("=")
        if not sep:
            name, path = (DEFAULT_MODEL_NAME if k == 0 else Path(e).stem), e
        if not name or not path or ":" in name:
            raise InputError(f"checkpoint must be FILE or NAME=FILE (NAME without ':'), "
                             f"got {e!r}", arg="checkpoint")
        out.append((name, path))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise InputError(f"checkpoint names must differ, got {names}", arg="checkpoint")
    return out


def fit_config(steps: Optional[str], schedule: str = "release"):
    """The release's FitConfig, optionally with other stage lengths ("40,80") and the
    ``transl`` schedule (``TRANSL_STAGES``) in place of the release's."""
    from ..fit.fitter import FIT_SCHEDULES, FitConfig, Stage

    if schedule not in FIT_SCHEDULES:
        raise InputError(f"fit_schedule must be one of {tuple(FIT_SCHEDULES)}, "
                         f"got {schedule!r}", arg="fit_schedule")
    stages = FIT_SCHEDULES[schedule]
    if not steps:
        return FitConfig(stages=stages)
    try:
        n = [int(s) for s in steps.split(",")]
    except ValueError:
        n = []
    if len(n) != len(stages) or min(n) < 0:
        raise InputError(f"fit_steps must be {len(stages)} comma-separated counts "
                         f">= 0, got {steps!r}", arg="fit_steps")
    return FitConfig(stages=tuple(Stage(k, s.params) for k, s in zip(n, stages)))


def load_data(spec: str, num: Optional[int], seed: int, crop_size: int,
              textures: Optional[str]):
    """``synth:POPULATION`` or an ``.npz`` test table."""
    check_data_spec(spec)
    if spec.startswith("synth:"):
        return synth_data(spec.split(":", 1)[1] or "test", 500 if num is None else num, seed,
                          crop_size, textures)
    return table_data(spec, num, seed, crop_size, textures)


def check_data_spec(spec: str) -> None:
    """InputError unless ``spec`` is synth:POPULATION of a known population or a file."""
    from ..body.population import POPULATION_NAMES

    if spec.startswith("synth:"):
        pop = spec.split(":", 1)[1] or "test"
        if pop not in POPULATION_NAMES:
            raise InputError(f"data {spec}: the synthetic populations are "
                             f"{', '.join('synth:' + p for p in POPULATION_NAMES)}", arg="data")
    elif not Path(spec).is_file():
        raise InputError(f"data {spec}: neither synth:POPULATION nor an existing file",
                         arg="data")


def check_eval_args(args) -> None:
    """Every ``nbf eval`` argument that can be checked without work, checked (InputError,
    CheckpointError, OutputError): nothing runs, and nothing is written, for a bad one."""
    for name, low in (("num", 1), ("batch_size", 1), ("search_chunk", 1), ("workers", 0)):
        v = getattr(args, name, None)
        if v is not None and v < low:
            raise InputError(f"{name} must be >= {low}, got {v}", arg=name)
    check_crop_size(args.crop_size)
    check_data_spec(args.data)
    if args.textures and not Path(args.textures).is_dir():
        raise InputError(f"textures {args.textures} is not a folder (DTD's root)",
                         arg="textures")
    if args.device is not None:
        check_device(args.device)
    for _, path in parse_checkpoints(args.checkpoint):
        if path is not None:
            check_network_file(path)
    check_output_folder(args.out)


def git_commit() -> str:
    root = Path(__file__).resolve().parents[3]
    try:
        head = subprocess.check_output(["git", "-C", str(root), "rev-parse", "HEAD"],
                                       text=True, stderr=subprocess.DEVNULL).strip()
        dirty = subprocess.check_output(["git", "-C", str(root), "status", "--porcelain",
                                         "--untracked-files=no"], text=True,
                                        stderr=subprocess.DEVNULL).strip()
        return head + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU {platform.processor() or platform.machine()} ({os.cpu_count()} cores)"


def eval_fit_config(args, device: torch.device):
    """The FitConfig of parsed ``nbf eval`` arguments (--fit-steps, --fit-schedule,
    --fit-option) on ``device`` (no CUDA graphs off CUDA)."""
    fcfg = fit_config(args.fit_steps, args.fit_schedule)
    try:
        fcfg = replace(fcfg, **dict(getattr(args, "fit_option", None) or ()))
    except ValueError as err:  # FitConfig's own checks (e.g. lr=-1): a clean message
        raise InputError(f"fit_option: {err}", arg="fit_option") from None
    if device.type != "cuda":
        fcfg = replace(fcfg, cuda_graph=False)
    return fcfg


def _pipeline(cls, path, device, config, gmm):
    from ..errors import CheckpointError

    try:
        return cls.from_pretrained(path, device, config, gmm)
    except FileNotFoundError as err:  # the shipped network is missing
        raise CheckpointError(f"checkpoint: {err}", arg="checkpoint") from None
    except Exception as err:  # torch.load / state-dict errors: all mean "not a usable file"
        raise CheckpointError(f"checkpoint {path} is not a usable nbf network file (corrupt, "
                              f"truncated or another format): {err}", arg="checkpoint") from None


def keypoint_settings(args, fit_options: dict) -> dict:
    """EvalConfig's keypoints / keypoint_weight / keypoint_file of ``--keypoints`` (InputError
    naming the extra when mediapipe is missing, or what is wrong with a keypoint file); the
    weight: ``--fit-option keypoint_weight`` or ``nbf.detect.KEYPOINT_WEIGHT``."""
    source = getattr(args, "keypoints", "none") or "none"
    if source == "none":
        return {}
    from .. import detect
    weight = float(fit_options.get("keypoint_weight", detect.KEYPOINT_WEIGHT))
    if source != "mediapipe":
        from .keypoints import KeypointFile
        if not Path(source).is_file():
            raise InputError(f"keypoints must be none, mediapipe or a keypoint file, got "
                             f"{source!r}", arg="keypoints")
        data = "synth:test" if args.data == "synth:" else args.data
        kf = KeypointFile(source, data=data, seed=args.seed, crop_size=args.crop_size)
        return dict(keypoints=source, keypoint_weight=weight, keypoint_file=kf)
    if not detect.available():
        from ..errors import InputError
        raise InputError("keypoints mediapipe: " + detect.HINT.split(": ", 1)[1],
                         arg="keypoints")
    return dict(keypoints=source, keypoint_weight=weight)


def eval_command(args) -> int:
    from ..fit.pipeline import NBFPipeline
    from .report import write_report

    check_eval_args(args)
    rank, world = dist_info()
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", rank)))
    fcfg = eval_fit_config(args, device)
    fit_options = dict(getattr(args, "fit_option", None) or ())
    ckpts = parse_checkpoints(args.checkpoint)
    gmm_path = getattr(args, "gmm", None)
    gmm = load_gmm(gmm_path, device) if gmm_path else None
    models = [EvalModel(n, _pipeline(NBFPipeline, p, device, fcfg, gmm)) for n, p in ckpts]
    data = load_data(args.data, args.num, args.seed, args.crop_size, args.textures)
    cfg = EvalConfig(settings=tuple(args.protocol), metric_protocol=args.metric_protocol,
                     batch_size=args.batch_size, search=args.search,
                     search_chunk=args.search_chunk, ablations=tuple(args.ablation or ()),
                     seed=args.seed, num_workers=args.workers,
                     show_progress=not args.quiet and rank == 0,
                     baseline=bool(getattr(args, "baseline", False)),
                     **keypoint_settings(args, fit_options))
    t0 = time.perf_counter()
    prefix = f"torchrun --nproc_per_node {world} -m nbf" if world > 1 else "nbf"
    meta = dict(command=f"{prefix} " + shlex.join(getattr(args, "argv", [])),
                commit=git_commit(), device=device_name(device), torch=torch.__version__,
                world_size=world, data=data.name, num_images=data.num_samples, seed=args.seed,
                crop_size=data.crop_size, metric_protocol=args.metric_protocol,
                search=args.search, ablations=list(cfg.ablations), baseline=cfg.baseline,
                keypoints=cfg.keypoints, keypoint_weight=cfg.keypoint_weight,
                textures=args.textures or "procedural test families",
                fit_steps=[s.steps for s in fcfg.stages],
                fit_stages=[list(s.params) for s in fcfg.stages],
                fit_options=fit_options, gmm=gmm_path,
                models={n: p or "shipped network" for n, p in ckpts})

    def write_partial(done: dict) -> None:  # after each setting but the last
        if len(done) < len(cfg.settings):
            write_report(args.out, done, dict(meta, total_seconds=round(
                time.perf_counter() - t0, 1), unfinished=[s for s in cfg.settings
                                                          if s not in done]))

    results = run_evaluation(models, data, cfg, device, rank, world, on_setting=write_partial)
    if rank != 0:
        return 0
    meta["total_seconds"] = round(time.perf_counter() - t0, 1)
    if cfg.keypoints != "none":
        from .keypoints import COUNTS
        meta["keypoints_found"] = dict(COUNTS)  # crops with a person detected, all settings
    paths = write_report(args.out, results, meta)
    from .report import markdown_table
    print("\n".join(markdown_table(results)))
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0
