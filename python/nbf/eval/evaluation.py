"""One evaluation from its options (``nbf eval``'s, as :class:`EvalOptions`): the options
checked before any work, the models and data loaded, the run, the report (rank 0 writes)."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch

from ..errors import (InputError, check_crop_size, check_device, check_network_file,
                      check_output_folder)
from ..loading import load_gmm
from .runner import EvalConfig, EvalModel, dist_info, run_evaluation, synth_data, table_data

DEFAULT_MODEL_NAME = "main"


@dataclass(frozen=True)
class EvalOptions:
    """What one evaluation compares, on which data, how. The fields are ``nbf eval``'s flags
    (``batch_size``: ``--batch-size``), so an error naming a field names the flag too; the
    defaults are the command's."""

    out: str  # the report's folder
    checkpoint: Tuple[str, ...] = ()  # FILE or NAME=FILE each; none: the shipped network
    data: str = "synth:test"  # synth:POPULATION or an mmhuman3d / SPIN .npz
    protocol: Tuple[str, ...] = ("clean",)  # occlusion settings (runner.SETTINGS)
    num: Optional[int] = None  # images (synthetic: 500; a table: all rows)
    seed: int = 1000
    batch_size: int = 16
    device: Optional[str] = None  # cpu or cuda (None: cuda if available)
    search: str = "regression"  # how the AdvOcc position is found (runner.SEARCHES)
    search_chunk: int = 64
    ablation: Tuple[str, ...] = ()  # runner.ABLATIONS
    baseline: bool = False  # add the constant-skeleton methods
    keypoints: str = "none"  # none, mediapipe or a keypoint file
    metric_protocol: str = "standard"
    textures: Optional[str] = None  # DTD's root (None: the procedural test families)
    crop_size: int = 320
    fit_steps: Optional[str] = None  # "N1,N2" (None: the release's)
    fit_schedule: str = "release"
    fit_option: Tuple[Tuple[str, Any], ...] = ()  # FitConfig fields (key, value)
    gmm: Optional[str] = None  # an SMPLify-format GMM pose prior file
    workers: int = 0
    show_progress: bool = True
    argv: Tuple[str, ...] = ()  # the command's arguments, quoted in the report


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


def check_options(opts: EvalOptions) -> None:
    """Every option that can be checked without work, checked (InputError, CheckpointError,
    OutputError): nothing runs, and nothing is written, for a bad one."""
    for name, low in (("num", 1), ("batch_size", 1), ("search_chunk", 1), ("workers", 0)):
        v = getattr(opts, name)
        if v is not None and v < low:
            raise InputError(f"{name} must be >= {low}, got {v}", arg=name)
    check_crop_size(opts.crop_size)
    check_data_spec(opts.data)
    if opts.textures and not Path(opts.textures).is_dir():
        raise InputError(f"textures {opts.textures} is not a folder (DTD's root)",
                         arg="textures")
    if opts.device is not None:
        check_device(opts.device)
    for _, path in parse_checkpoints(opts.checkpoint):
        if path is not None:
            check_network_file(path)
    check_output_folder(opts.out)


def git_commit() -> str:
    """The commit the report records: $NBF_COMMIT when set (for a copy of the tree whose git
    metadata is missing or stale), else the checkout's HEAD with "-dirty" when a tracked file
    differs from it, "unknown" without git."""
    commit = os.environ.get("NBF_COMMIT")
    if commit:
        return commit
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


def eval_fit_config(opts: EvalOptions, device: torch.device):
    """The FitConfig of ``opts`` (fit_steps, fit_schedule, fit_option) on ``device`` (no CUDA
    graphs off CUDA)."""
    fcfg = fit_config(opts.fit_steps, opts.fit_schedule)
    try:
        fcfg = replace(fcfg, **dict(opts.fit_option))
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


def keypoint_settings(opts: EvalOptions, fit_options: dict) -> dict:
    """EvalConfig's keypoints / keypoint_weight / keypoint_file of ``opts.keypoints`` (InputError
    naming the extra when mediapipe is missing, or what is wrong with a keypoint file); the
    weight: the fit option keypoint_weight or ``nbf.detect.KEYPOINT_WEIGHT``."""
    source = opts.keypoints or "none"
    if source == "none":
        return {}
    from .. import detect
    weight = float(fit_options.get("keypoint_weight", detect.KEYPOINT_WEIGHT))
    if source != "mediapipe":
        from .keypoints import KeypointFile
        if not Path(source).is_file():
            raise InputError(f"keypoints must be none, mediapipe or a keypoint file, got "
                             f"{source!r}", arg="keypoints")
        data = "synth:test" if opts.data == "synth:" else opts.data
        kf = KeypointFile(source, data=data, seed=opts.seed, crop_size=opts.crop_size)
        return dict(keypoints=source, keypoint_weight=weight, keypoint_file=kf)
    if not detect.available():
        from ..errors import InputError
        raise InputError("keypoints mediapipe: " + detect.HINT.split(": ", 1)[1],
                         arg="keypoints")
    return dict(keypoints=source, keypoint_weight=weight)


def evaluate(opts: EvalOptions) -> Optional[Tuple[Dict[str, dict], Dict[str, Path]]]:
    """Run the evaluation ``opts`` describes and write its report into ``opts.out``. Returns
    (results by setting, the report's files) on rank 0, None on the other ranks."""
    from ..fit.pipeline import NBFPipeline
    from .report import write_report

    check_options(opts)
    rank, world = dist_info()
    device = torch.device(opts.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", rank)))
    fcfg = eval_fit_config(opts, device)
    fit_options = dict(opts.fit_option)
    ckpts = parse_checkpoints(opts.checkpoint)
    gmm_path = opts.gmm
    gmm = load_gmm(gmm_path, device) if gmm_path else None
    models = [EvalModel(n, _pipeline(NBFPipeline, p, device, fcfg, gmm)) for n, p in ckpts]
    data = load_data(opts.data, opts.num, opts.seed, opts.crop_size, opts.textures)
    cfg = EvalConfig(settings=tuple(opts.protocol), metric_protocol=opts.metric_protocol,
                     batch_size=opts.batch_size, search=opts.search,
                     search_chunk=opts.search_chunk, ablations=tuple(opts.ablation or ()),
                     seed=opts.seed, num_workers=opts.workers,
                     show_progress=opts.show_progress and rank == 0,
                     baseline=bool(opts.baseline),
                     **keypoint_settings(opts, fit_options))
    t0 = time.perf_counter()
    prefix = f"torchrun --nproc_per_node {world} -m nbf" if world > 1 else "nbf"
    meta = dict(command=f"{prefix} " + shlex.join(opts.argv),
                commit=git_commit(), device=device_name(device), torch=torch.__version__,
                world_size=world, data=data.name, num_images=data.num_samples, seed=opts.seed,
                crop_size=data.crop_size, metric_protocol=opts.metric_protocol,
                search=opts.search, ablations=list(cfg.ablations), baseline=cfg.baseline,
                keypoints=cfg.keypoints, keypoint_weight=cfg.keypoint_weight,
                textures=opts.textures or "procedural test families",
                fit_steps=[s.steps for s in fcfg.stages],
                fit_stages=[list(s.params) for s in fcfg.stages],
                fit_options=fit_options, gmm=gmm_path,
                models={n: p or "shipped network" for n, p in ckpts})

    def write_partial(done: dict) -> None:  # after each setting but the last
        if len(done) < len(cfg.settings):
            write_report(opts.out, done, dict(meta, total_seconds=round(
                time.perf_counter() - t0, 1), unfinished=[s for s in cfg.settings
                                                          if s not in done]))

    results = run_evaluation(models, data, cfg, device, rank, world, on_setting=write_partial)
    if rank != 0:
        return None
    meta["total_seconds"] = round(time.perf_counter() - t0, 1)
    if cfg.keypoints != "none":
        from .keypoints import COUNTS
        meta["keypoints_found"] = dict(COUNTS)  # crops with a person detected, all settings
    return results, write_report(opts.out, results, meta)
