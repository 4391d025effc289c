"""The training configuration: typed, frozen dataclasses, read from a JSON or TOML file.

A file gives any subset of the fields, nested by section (``[optim]`` in TOML, ``"optim":
{...}`` in JSON); the rest keep their defaults. Unknown keys and values of the wrong type are
errors that name the key, so a typo never silently trains with a default.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Tuple

from ..errors import ConfigError, check_crop_size
from ..model.bank import DEFAULT_BACKGROUND_PER_IMAGE, DEFAULT_MOMENTUM, DEFAULT_QUEUE_SIZE
from ..model.net import NetConfig
from ..model.resnet import RESNET_LAYERS
from ..nbv.orientation import SCHEMES


@dataclass(frozen=True)
class NBVSettings:
    """The Neural Body Volume whose kernels the bank holds.

    num_kernels: N (paper and release 858).
    orientation_scheme: "depth" (signed sectors of the limb's depth component, O = 4 or 2),
        "paper" (O directions on the camera y–z circle) or "release" (O = 3); see
        ``nbf.nbv.orientation``.
    num_orientations: O; 1 (paper scheme) for the paper's "no 3D-aware features" ablation.
    precision: "spacing" (per-kernel, from the neighbour spacing) or "constant" (release).
    """

    num_kernels: int = 858
    orientation_scheme: str = "depth"
    num_orientations: int = 4
    precision: str = "spacing"


@dataclass(frozen=True)
class DataSettings:
    """Where the training images come from.

    source: "synth" (the synthetic engine, rendered on the fly) or "spin" (a SPIN-style
        annotation .npz, e.g. one written by ``nbf data synth``, read with its images).
    path: the annotation file for source "spin".
    population: the synthetic engine's people: "train" (default), "test" or "template".
    crop_size: image side in pixels (320 in the method; a multiple of 32).
    num_samples: size of the synthetic index space; step t reads samples t·B … (mod this).
    seed: seed of the synthetic engine and of the shuffling of a table.
    occluder_prob: probability of random occluders per synthetic image.
    patch_prob, patch_size: probability of a textured square occluder pasted on the crop after
        augmentation (the AdvOcc protocol's kind of occluder) and the range of its side in
        crop pixels (synthetic source only; 0: none).
    patch_placement: where the patch's centre falls: "uniform" (anywhere in the crop),
        "centre" (normal about the crop's centre, sd a sixth of the side: mostly on the body)
        or "torso" (on the segment from the pelvis to the neck, uniform along it, with a
        normal jitter of a quarter of its length: on the chest, belly and shoulders).
    augment: flip / scale / rotation / colour augmentation.
    workers: DataLoader worker processes per rank (0: load in the training process).
    prefetch: batches each worker prepares ahead.
    engine: who makes synthetic crops: "gpu" (``nbf.data.synth_gpu``: workers draw, the
        training device paints), "cpu" (``SynthPeople`` in the workers), or "auto": "gpu"
        when training on CUDA with a population of people, else "cpu".
    """

    source: str = "synth"
    path: Optional[str] = None
    population: str = "train"
    crop_size: int = 320
    num_samples: int = 10_000_000
    seed: int = 0
    occluder_prob: float = 0.25
    patch_prob: float = 0.0
    patch_size: Tuple[int, ...] = (40, 120)
    patch_placement: str = "uniform"
    augment: bool = True
    workers: int = 4
    prefetch: int = 4
    engine: str = "auto"


@dataclass(frozen=True)
class LossSettings:
    """Loss terms and weights (docs/method.md section 5; regression weights are the release's).

    contrastive: False trains without the contrastive term (the paper's ablation).
    contrastive_weight: weight of the contrastive cross-entropy.
    temperature: softmax temperature of the contrastive term (0.07).
    background_weight: exp-space weight of the background rows in its softmax (0.005).
    repulsion_weight: weight of the background-repulsion term (mean cosine of background
        features to every kernel feature); docs/method.md gives no value, 1 is this project's.
    joints3d, joints2d, pose, betas, cam_scale: regression weights (300, 150, 60, 0.06, 1).
    momentum: bank momentum m in φ ← normalize(m φ + (1 − m) x̄) (0.9).
    queue_size: background queue length (2160).
    background_per_image: background features pushed per image (10).
    repulsion_form: ``"mean"`` (the release: mean cosine to every bank row) or ``"nearest"``
        (τ · logsumexp(cos / τ) over the rows at the contrastive temperature: the rows a
        background feature matches get the gradient) or ``"classify"`` (τ times the
        cross-entropy of the background model, the fitter's background score, against the
        rows: ``"nearest"`` with the background model as one more class, so the pixel is also
        pulled towards it).
    repulsion_halo_per_image: background features per image added to the repulsion term only,
        drawn from the off-body pixels within ``repulsion_halo_px`` feature pixels of the
        person, where a stride-4 network smears the body (0: none, the release).
    mirror_negative_weight: w ≥ 1 weighs the rows of the query's mirror limb (left calf ↔
        right calf) w times in the contrastive softmax (1: off, the release).
    foreground_weight: weight of the foreground / background term (``losses.
        foreground_background_loss``: the fitter's best-row-against-background decision as a
        binary cross-entropy; 0: off), on ``foreground_per_image`` body pixels and as many
        background pixels (the halo's too when ``repulsion_halo_per_image`` > 0) per image.
    """

    contrastive: bool = True
    contrastive_weight: float = 1.0
    temperature: float = 0.07
    background_weight: float = 0.005
    repulsion_weight: float = 1.0
    joints3d: float = 300.0
    joints2d: float = 150.0
    pose: float = 60.0
    betas: float = 0.06
    cam_scale: float = 1.0
    momentum: float = DEFAULT_MOMENTUM
    queue_size: int = DEFAULT_QUEUE_SIZE
    background_per_image: int = DEFAULT_BACKGROUND_PER_IMAGE
    repulsion_form: str = "mean"
    repulsion_halo_per_image: int = 0
    repulsion_halo_px: int = 2
    mirror_negative_weight: float = 1.0
    foreground_weight: float = 0.0
    foreground_per_image: int = 64


@dataclass(frozen=True)
class OptimSettings:
    """Optimiser and schedule.

    optimizer: "adam" (paper) or "adamw".
    lr: peak learning rate (paper 5e-5).
    weight_decay: decoupled for adamw, L2 for adam.
    schedule: "constant", "cosine" (to lr·min_lr_ratio at the last step) or "step"
        (×0.1 at each of step_milestones).
    warmup_steps: linear warm-up from 0.
    min_lr_ratio: final lr of the cosine schedule, relative to lr.
    step_milestones: steps of the "step" schedule.
    grad_clip: max global gradient norm (0: no clipping).
    accumulation: micro-batches per optimiser step.
    """

    optimizer: str = "adam"
    lr: float = 5e-5
    weight_decay: float = 0.0
    schedule: str = "cosine"
    warmup_steps: int = 500
    min_lr_ratio: float = 0.01
    step_milestones: Tuple[int, ...] = ()
    grad_clip: float = 10.0
    accumulation: int = 1


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    steps: optimiser steps in all (a resumed run continues to this).
    batch_size: images per micro-batch per process (the global batch is batch_size ×
        processes × accumulation).
    seed: seed of the initial weights, the bank and each rank's sampling streams.
    amp: bf16 autocast on CUDA (ignored on the CPU, which trains in float32).
    compile: ``torch.compile`` the network's forward on CUDA (its backward with it); ignored
        on the CPU, and where compiling fails at the first step the run goes on eagerly with a
        warning. It changes the speed, not what is computed (to rounding); a resumed run may
        turn it on or off.
    device: "auto" (CUDA when available), "cpu" or "cuda".
    log_every: steps between log lines (JSON lines, progress bar, TensorBoard).
    checkpoint_every: steps between checkpoints (also written at the end).
    keep_checkpoints: step checkpoints kept besides ``last.ckpt`` (0: only the last).
    time_budget_s: wall-clock seconds of training the run may take, summed over its
        resumptions (the checkpoint keeps the seconds spent; 0: no limit). Once the step rate
        is measured, ``steps`` shrinks to what fits, so that the learning-rate schedule still
        ends; the run stops, checkpointed, when the budget is spent.
    init: a pretrained network file (``nbf.train.checkpoint.export_pretrained``; "shipped":
        the network inside the package) whose network and bank start the run, to fine-tune
        it on other data or for longer; ``model`` and ``nbv`` must be the file's. The
        optimiser and the schedule start afresh. Ignored by a resumed run.
    """

    model: NetConfig = field(default_factory=NetConfig)
    nbv: NBVSettings = field(default_factory=NBVSettings)
    data: DataSettings = field(default_factory=DataSettings)
    loss: LossSettings = field(default_factory=LossSettings)
    optim: OptimSettings = field(default_factory=OptimSettings)
    steps: int = 1000
    batch_size: int = 64
    seed: int = 0
    amp: bool = True
    compile: bool = False
    device: str = "auto"
    log_every: int = 10
    checkpoint_every: int = 500
    keep_checkpoints: int = 0
    time_budget_s: float = 0.0
    init: Optional[str] = None

    def __post_init__(self):
        _check_choice("nbv.orientation_scheme", self.nbv.orientation_scheme, SCHEMES)
        _check_choice("nbv.precision", self.nbv.precision, ("spacing", "constant"))
        _check_choice("data.source", self.data.source, ("synth", "spin"))
        _check_choice("data.engine", self.data.engine, ("auto", "cpu", "gpu"))
        if self.data.engine == "gpu" and (self.data.source != "synth"
                                          or self.data.population == "template"):
            raise ConfigError("data.engine = 'gpu' paints synthetic people: it needs "
                              "data.source = 'synth' and data.population 'train' or 'test'")
        d = self.data
        if not 0.0 <= d.patch_prob <= 1.0:
            raise ConfigError(f"data.patch_prob must be in [0, 1], got {d.patch_prob}")
        if d.patch_prob > 0 and (len(d.patch_size) != 2
                                 or not 1 <= d.patch_size[0] <= d.patch_size[1] <= d.crop_size):
            raise ConfigError(f"data.patch_size must be [low, high] with 1 <= low <= high <= "
                              f"data.crop_size, got {list(d.patch_size)}")
        from ..data.occlusion import PATCH_PLACEMENTS

        _check_choice("data.patch_placement", d.patch_placement, PATCH_PLACEMENTS)
        if d.patch_prob > 0 and d.source != "synth":
            raise ConfigError("data.patch_prob > 0 draws the patches' textures from the synthetic "
                              "engine: it needs data.source = 'synth'")
        _check_choice("optim.optimizer", self.optim.optimizer, ("adam", "adamw"))
        _check_choice("optim.schedule", self.optim.schedule, ("constant", "cosine", "step"))
        _check_choice("device", self.device, ("auto", "cpu", "cuda"))
        _check_choice("loss.repulsion_form", self.loss.repulsion_form,
                      ("mean", "nearest", "classify"))
        if self.loss.mirror_negative_weight < 1.0:
            raise ConfigError("loss.mirror_negative_weight must be >= 1 (1: off), got "
                              f"{self.loss.mirror_negative_weight}")
        if self.loss.foreground_weight < 0 or self.loss.foreground_per_image < 1:
            raise ConfigError("loss.foreground_weight must be >= 0 and "
                              "loss.foreground_per_image >= 1")
        if self.loss.repulsion_halo_per_image < 0 or self.loss.repulsion_halo_px < 1:
            raise ConfigError("loss.repulsion_halo_per_image must be >= 0 and "
                              "loss.repulsion_halo_px >= 1")
        for name, v in (("steps", self.steps), ("batch_size", self.batch_size),
                        ("log_every", self.log_every), ("checkpoint_every", self.checkpoint_every),
                        ("optim.accumulation", self.optim.accumulation),
                        ("nbv.num_kernels", self.nbv.num_kernels),
                        ("nbv.num_orientations", self.nbv.num_orientations)):
            if v < 1:
                raise ConfigError(f"{name} must be >= 1, got {v}")
        if self.time_budget_s < 0:
            raise ConfigError(f"time_budget_s must be >= 0, got {self.time_budget_s}")
        if self.init and self.model.backbone_weights:
            raise ConfigError("init and model.backbone_weights are exclusive: the init file "
                              "holds the backbone already")
        _check_choice("model.backbone_depth", self.model.backbone_depth, sorted(RESNET_LAYERS))
        _check_choice("model.encoder_stages", self.model.encoder_stages, (3, 4))
        check_crop_size(self.data.crop_size, "data.crop_size", ConfigError)
        if self.data.source == "spin" and not self.data.path:
            raise ConfigError("data.path is required for data.source = 'spin'")


def _check_choice(name: str, value: str, choices) -> None:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {list(choices)}, got {value!r}")


def config_to_dict(config) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config)))


def config_from_dict(d: dict, cls=TrainConfig, where: str = ""):
    """Build ``cls`` from a (nested) dict: unknown keys and wrong types raise ValueError."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where or 'config'} must be a table of keys, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"unknown config key(s) {[where + k for k in unknown]}; "
                         f"known in {where.rstrip('.') or 'the top level'}: {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], where + k) for k, v in d.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:  # a nested class's own checks
        raise ConfigError(f"{where.rstrip('.') or 'config'}: {err}") from None


def _coerce(value: Any, hint, key: str):
    if dataclasses.is_dataclass(hint):
        return config_from_dict(value, hint, key + ".")
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union:  # Optional[X]
        if value is None:
            return None
        return _coerce(value, next(a for a in args if a is not type(None)), key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key {key} must be a list, got {value!r}")
        return tuple(_coerce(v, args[0], f"{key}[]") for v in value)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, str, bool, float) and (type(value) is not hint):
        raise ConfigError(f"config key {key} must be {hint.__name__}, got {value!r}")
    return value


def load_config(path: str | Path) -> TrainConfig:
    """Read a TrainConfig from a ``.json`` or ``.toml`` file; ConfigError names the file and
    what is wrong in it."""
    path = Path(path)
    if path.suffix not in (".json", ".toml"):
        raise ConfigError(f"config file {path}: use a .json or .toml file", arg="config")
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist", arg="config")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"config file {path} cannot be read: {err}", arg="config") from None
    try:
        if path.suffix == ".toml":
            import tomllib  # Python >= 3.11

            d = tomllib.loads(text)
        else:
            d = json.loads(text)
    except ValueError as err:  # JSONDecodeError and TOMLDecodeError are ValueErrors
        raise ConfigError(f"config file {path} does not parse: {err}", arg="config") from None
    try:
        return config_from_dict(d)
    except ConfigError as err:
        raise ConfigError(f"config file {path}: {err}", arg="config") from None
