"""A fitting pipeline from a network file: the checks and errors every application shares.

``nbf fit``, ``nbf demo`` and ``nbf eval`` all start from a network file (the shipped one by
default), a fitting schedule, options of ``FitConfig`` and perhaps a GMM pose prior. This
module turns those into an ``NBFPipeline`` (or a prior), raising the package's errors with the
names of the Python arguments (``device``, ``schedule``, ``options``, ``gmm``); the command
lines translate them into their own flags.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Optional

from nbf.errors import CheckpointError, InputError, check_device, check_network_file
from nbf.fit import FIT_SCHEDULES, FitConfig, load_gmm_prior
from nbf.fit.pipeline import NBFPipeline
from nbf.model.net import PRETRAINED_PATH


def load_pipeline(checkpoint: Optional[str] = None, device: str = "cpu", steps_scale: float = 1.0,
                  config=None, schedule: str = "release", options=(), gmm: Optional[str] = None):
    """``NBFPipeline`` of a file written by ``export_pretrained`` (default: the shipped one),
    fitting with the named schedule (``nbf.fit.FIT_SCHEDULES``; ignored when ``config`` is
    given) scaled by ``steps_scale``, with ``options`` ((FitConfig field, value) pairs)
    applied, and ``gmm`` (an SMPLify-format pose prior file) added to the fitter. Raises
    InputError naming an unknown schedule or an unavailable device, CheckpointError naming a
    missing, corrupt or foreign file (a training checkpoint as such)."""
    check_device(device)
    if schedule not in FIT_SCHEDULES:
        raise InputError(f"schedule must be one of {tuple(FIT_SCHEDULES)}, got {schedule!r}",
                         arg="schedule")
    path = Path(checkpoint) if checkpoint else PRETRAINED_PATH
    if not checkpoint and not path.is_file():
        raise CheckpointError(f"no trained network is shipped with this nbf ({path} is "
                              "missing): name a network file (one written by "
                              "nbf.train.checkpoint.export_pretrained)", arg="checkpoint")
    check_network_file(path)
    cfg = config or FitConfig(stages=FIT_SCHEDULES[schedule],
                              cuda_graph=device.startswith("cuda"))
    try:
        cfg = replace(cfg, **dict(options))
    except (TypeError, ValueError) as err:
        raise InputError(f"options: {err}", arg="options") from None
    cfg = scale_steps(cfg, steps_scale)
    prior = load_gmm(gmm, device) if gmm else None
    try:
        return NBFPipeline.from_pretrained(str(path), device=device, config=cfg, gmm=prior)
    except Exception as err:  # torch.load / state-dict errors: all mean "not a usable file"
        raise CheckpointError(f"checkpoint {path} is not a usable nbf network file "
                              f"(corrupt, truncated or another format): {err}",
                              arg="checkpoint") from None


def load_gmm(path: str, device="cpu"):
    """The GMM pose prior of an SMPLify-format file; InputError names a missing or bad one."""
    try:
        return load_gmm_prior(path).to(device)
    except Exception as err:  # missing, not a pickle, wrong arrays: all mean "not usable"
        raise InputError(f"gmm {path}: not a usable SMPLify-format GMM file ({err})",
                         arg="gmm") from None


def scale_steps(config, factor: float):
    """``config`` with every stage's step count times ``factor`` (at least 1 step a stage)."""
    if not factor > 0:
        raise InputError(f"steps_scale must be > 0, got {factor}", arg="steps_scale")
    if factor == 1.0:
        return config
    stages = tuple(replace(s, steps=max(1, int(round(s.steps * factor)))) for s in config.stages)
    return replace(config, stages=stages)
