"""``nbf train``: 3D-aware contrastive training of the feature extractor with the regression
head (docs/method.md section 5), on one device or under torchrun (DDP: NCCL on GPUs, gloo on CPUs).

Per optimiser step and micro-batch: labels at feature resolution (``labels.batch_labels``),
the network's forward, the losses against the current bank, backward (DDP averages the
gradients); after the last micro-batch gradient clipping, the optimiser and the schedule.
The bank is then updated from the batch's ground-truth labels (sums and counts all-reduced)
and the background queue is fed (samples all-gathered), so every rank keeps the same bank.

Output folder: ``config.json``, ``log.jsonl`` (one JSON object per logged step: losses,
learning rate, images/s, share of time waiting for data), ``loss_curve.png``, ``last.ckpt``
(and ``step_XXXXXXX.ckpt`` when ``keep_checkpoints`` > 0), TensorBoard scalars in ``tb/``
when the tensorboard package is installed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import random
import time
import warnings
from pathlib import Path
from typing import Callable, Dict, Optional

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset

from ..body import load_template
from ..body.rotations import rot6d_to_matrix
from ..errors import ConfigError
from ..metrics import procrustes_rotation_deg
from ..model import FeatureBank, NBFNet, NetConfig
from ..model.bank import id_sums, label_ids, sample_background
from ..model.unet import OUTPUT_STRIDE
from ..nbv import NeuralBodyVolume
from . import losses as L
from .checkpoint import (CheckpointError, StopOnSignal, load_checkpoint, remove_stale_temporaries,
                         rng_state, save_checkpoint, set_rng_state)
from .config import TrainConfig, config_to_dict
from .data import StepSampler, build_dataset, collate
from .labels import batch_labels
from .plot import draw_loss_curve

# Config fields a resumed run may change (they do not alter what is computed; init is read only
# by a fresh run, the checkpoint holds what it started from).
RESUMABLE_CHANGES = {"steps", "time_budget_s", "log_every", "checkpoint_every", "keep_checkpoints",
                     "device", "data.workers", "data.prefetch", "init", "compile"}
REGRESSION_TERMS = ("joints3d", "joints2d", "pose", "betas", "cam_scale")


# a resumed run whose sampling state cannot be restored reseeds at seed · 7919 + 1 + rank +
# RESEED_STRIDE · step: far from every rank's first seed
RESEED_STRIDE = 1_000_003


def setup_distributed(device_kind: str) -> tuple[int, int, int]:
    """(rank, world size, local rank); initialises the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device_kind == "cuda" else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0"))
    return 0, 1, 0


# A time budget (TrainConfig.time_budget_s) measures the step rate from the step BUDGET_SKIP
# (after the data workers start and cuDNN chooses its algorithms) and, BUDGET_PROBE steps later
# and at every log step after, sets ``steps`` to what fits at the mean rate since then, never
# above the configured steps. BUDGET_MARGIN leaves room for the checkpoints and the last log.
BUDGET_SKIP, BUDGET_PROBE, BUDGET_MARGIN = 20, 30, 0.95


def _lr_lambda(cfg: TrainConfig, total_steps: Optional[Callable[[], int]] = None):
    """The learning-rate factor at a step; ``total_steps`` (default: cfg.steps) is read at every
    call, so a run whose time budget shrinks its steps still ends its cosine."""
    o = cfg.optim
    total_steps = total_steps or (lambda: cfg.steps)

    def factor(step: int) -> float:
        if o.warmup_steps and step < o.warmup_steps:
            return (step + 1) / o.warmup_steps
        if o.schedule == "cosine":
            t = min(1.0, (step - o.warmup_steps) / max(1, total_steps() - o.warmup_steps))
            return o.min_lr_ratio + (1 - o.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))
        if o.schedule == "step":
            return 0.1 ** sum(step >= m for m in o.step_milestones)
        return 1.0
    return factor


class Trainer:
    """Builds everything from a TrainConfig; :meth:`run` trains to ``config.steps``.

    dataset: overrides the config's data source (tests); resume: continue from
    ``out_dir/last.ckpt``.
    """

    def __init__(self, config: TrainConfig, out_dir: str | os.PathLike, resume: bool = False,
                 dataset: Optional[Dataset] = None, show_progress: bool = True):
        self.config = config
        self.out = Path(out_dir)
        kind = config.device if config.device != "auto" else (
            "cuda" if torch.cuda.is_available() else "cpu")
        self.rank, self.world, local = setup_distributed(kind)
        self.device = torch.device(f"cuda:{local}" if kind == "cuda" else "cpu")
        if kind == "cuda":
            torch.cuda.set_device(self.device)
            # one input shape all run long: let cuDNN time its convolution algorithms once;
            # the losses' float32 products (queries against 3,432 bank rows) on tensor cores
            torch.backends.cudnn.benchmark = True
            torch.backends.cuda.matmul.allow_tf32 = True
        self.show_progress = show_progress and self.rank == 0
        torch.manual_seed(config.seed)  # the same initial weights and bank on every rank
        n = config.nbv
        self.nbv = NeuralBodyVolume.from_settings(load_template(),
                                                  dataclasses.asdict(n)).to(self.device)
        self.adjacency = self.nbv.adjacency_matrix()
        self.mirror = (L.mirror_limb_mask(self.nbv.kernel_limb)
                       if config.loss.mirror_negative_weight != 1.0 else None)
        self.net = NBFNet(config.model).to(self.device)
        self.net.use_autocast = config.amp
        if kind == "cuda":
            self.net = self.net.to(memory_format=torch.channels_last)
        self.bank = FeatureBank(n.num_kernels, n.num_orientations, config.model.feature_dim,
                                config.loss.queue_size, config.loss.momentum,
                                torch.Generator().manual_seed(config.seed)).to(self.device)
        self.model = (DistributedDataParallel(self.net, device_ids=[self.device] if kind == "cuda"
                                              else None) if self.world > 1 else self.net)
        self._compiled = _compiled_forward(self.model, config.compile and kind == "cuda")
        opt = torch.optim.AdamW if config.optim.optimizer == "adamw" else torch.optim.Adam
        # on CUDA the fused kernel: one launch for all parameters instead of several per tensor
        self.optimizer = opt(self.net.parameters(), lr=config.optim.lr,
                             weight_decay=config.optim.weight_decay,
                             **({"fused": True} if kind == "cuda" else {}))
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, _lr_lambda(config, lambda: self.config.steps))
        # per-rank streams: background sampling here, anything global elsewhere
        # (on the training device: a CUDA step draws its background samples there)
        self.sample_gen = torch.Generator(device=self.device).manual_seed(
            config.seed * 7919 + 1 + self.rank)
        random.seed(config.seed + self.rank)
        np.random.seed(config.seed + self.rank)
        torch.manual_seed(config.seed + 1 + self.rank)
        self.step = 0
        # the configured steps: a time budget may shrink config.steps, never raise it above this
        self.planned_steps = config.steps
        # seconds spent in run() before this one, summed over the resumptions (the time budget
        # is the whole run's); _t_run: when the current run() began (None outside run())
        self.train_seconds = 0.0
        self._t_run: Optional[float] = None
        self._budget_said: Optional[int] = None  # the end step the last budget message named
        self.history: list[dict] = []
        # SIGINT / SIGTERM end run() at a step boundary with a checkpoint (installed by train())
        self.stop = StopOnSignal()
        if self.rank == 0 and self.out.is_dir():
            remove_stale_temporaries(self.out)  # of a save killed mid-write
        if resume:
            self._resume(self.out / "last.ckpt")
        elif config.init:
            self._init_from(config.init)
        self.dataset = dataset if dataset is not None else build_dataset(config.data)
        self._tb = None
        self._compile_ok = False  # set at the first compiled forward that returns

    # ------------------------------------------------------------------ losses

    def losses(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Forward and every loss term of one micro-batch (``total`` the weighted sum); also
        returns the tensors the bank update needs under ``_ids``, ``_features``, ``_bg``."""
        cfg, lc = self.config, self.config.loss
        out = self.forward(batch["image"])
        feats = out.features
        lab = batch_labels(self.nbv, batch, feats.shape[-2:], OUTPUT_STRIDE)
        O = self.bank.num_orientations
        ids = label_ids(lab.kernel_map, lab.orientation_map, lab.occluded_map, O)
        terms: Dict[str, torch.Tensor] = {}
        bg_x, bg_ok = sample_background(feats, lab.kernel_map, lc.background_per_image,
                                        self.sample_gen)
        zero = feats.new_zeros(())
        if lc.contrastive:
            sums, counts = id_sums(feats, ids, self.bank.num_rows)
            q, rows = L.kernel_queries(sums, counts)
            terms["contrastive"] = L.contrastive_loss(
                q, rows, self.bank.rows(), self.bank.background, self.adjacency, O,
                lc.temperature, lc.background_weight, self.mirror, lc.mirror_negative_weight)
            rx, rok = bg_x, bg_ok
            if lc.repulsion_halo_per_image > 0:
                # sample_background draws where its map is < 0: hand it the halo so
                halo = L.halo_map(lab.kernel_map, lc.repulsion_halo_px)
                hx, hok = sample_background(feats, torch.where(halo, -1, 0),
                                            lc.repulsion_halo_per_image, self.sample_gen)
                rx, rok = torch.cat([rx, hx]), torch.cat([rok, hok])
            if lc.repulsion_form == "classify":
                terms["repulsion"] = L.background_classification_loss(
                    rx, rok, self.bank.rows(), self.bank.background_feature(), lc.temperature)
            elif lc.repulsion_form == "nearest":
                terms["repulsion"] = L.nearest_repulsion_loss(rx, rok, self.bank.rows(),
                                                              lc.temperature)
            else:
                terms["repulsion"] = L.repulsion_loss(rx, rok, self.bank.rows())
            if lc.foreground_weight > 0:
                fx, fok = sample_background(feats, torch.where(ids >= 0, -1, 0),
                                            lc.foreground_per_image, self.sample_gen)
                bx, bok = sample_background(feats, lab.kernel_map, lc.foreground_per_image,
                                            self.sample_gen)
                if lc.repulsion_halo_per_image > 0:
                    bx, bok = torch.cat([bx, hx]), torch.cat([bok, hok])
                terms["foreground"] = L.foreground_background_loss(
                    fx, fok, bx, bok, self.bank.rows(), self.bank.background_feature(),
                    lc.temperature)
        rot = rot6d_to_matrix(out.pose6d)
        joints = self.nbv(betas=out.betas, global_orient=rot[:, 0], body_pose=rot[:, 1:]).joints
        terms.update(L.regression_losses(rot, out.betas, out.cam, joints, batch,
                                         cfg.data.crop_size))
        # for the log's turn_deg (mean_turn_deg), computed at log steps only: its SVD
        # synchronises a CUDA device with the host, which the steps in between never do
        terms["_turn"] = (joints.detach(), batch["smpl_joints3d"], batch["has_smpl_joints"])
        total = zero
        if lc.contrastive:
            total = total + lc.contrastive_weight * terms["contrastive"] \
                + lc.repulsion_weight * terms["repulsion"]
            if lc.foreground_weight > 0:
                total = total + lc.foreground_weight * terms["foreground"]
        for name in REGRESSION_TERMS:
            total = total + getattr(lc, name) * terms[name]
        terms["total"] = total
        terms["_ids"], terms["_features"], terms["_bg"] = ids, feats.detach(), (bg_x, bg_ok)
        if lc.contrastive:  # the bank's update reuses the sums (one splat a step, not two),
            # summed over the batch here so that the [B, N·O, D] tensor does not outlive the step
            terms["_sums"] = (sums.detach().sum(0, keepdim=True), counts.sum(0, keepdim=True))
        return terms

    def forward(self, image: torch.Tensor):
        """The network's forward, compiled when ``config.compile`` is on and the device is
        CUDA. A compile that fails (no compiler, an unsupported op) is reported once and the run
        goes on eagerly: the first call compiles the forward and the backward on this batch,
        leaving no trace (gradients and BatchNorm statistics restored), or falls back. A later
        recompile that fails in the forward falls back too; one in the backward ends the run."""
        self._check_compile(image)
        if self._compiled is not None:
            try:
                return self._compiled(image)
            except torch._dynamo.exc.TorchDynamoException as err:
                # a recompile that fails on a later batch (another input layout): eager from
                # here on; an error of the step itself comes back from the eager call below
                first = str(err).splitlines()[0] if str(err) else ""
                warnings.warn(f"nbf train: torch.compile failed at step {self.step} "
                              f"({type(err).__name__}: {first}); training eagerly",
                              RuntimeWarning, stacklevel=2)
                self._compiled = None
        return self.model(image)

    def _check_compile(self, image: torch.Tensor) -> None:
        """While the compile is unchecked: compile both ways on ``image`` (no trace left), or
        report the failure once and go on eagerly."""
        if self._compiled is None or self._compile_ok:
            return
        try:
            self._compile_both_ways(image)
        except Exception as err:
            warnings.warn(f"nbf train: torch.compile failed ({type(err).__name__}: "
                          f"{str(err).splitlines()[0] if str(err) else ''}); training "
                          "eagerly", RuntimeWarning, stacklevel=3)
            self._compiled = None
        else:
            self._compile_ok = True

    def _compile_both_ways(self, image: torch.Tensor) -> None:
        """One compiled forward and backward of ``image`` (the backward compiles lazily, at its
        first call), then the gradients and buffers as they were before."""
        grads = [p.grad for p in self.net.parameters()]
        buffers = {k: v.clone() for k, v in self.net.named_buffers()}
        try:
            out = self._compiled(image)
            (out.features.sum() + out.pose6d.sum() + out.betas.sum() + out.cam.sum()).backward()
        finally:
            for p, g in zip(self.net.parameters(), grads):
                p.grad = g
            with torch.no_grad():
                for k, v in self.net.named_buffers():
                    v.copy_(buffers[k])

    # ------------------------------------------------------------------ loop

    def _gpu_engine(self):
        """The GPU data engine of this run, or None where the CPU engine makes the crops
        (``DataSettings.engine``)."""
        from ..body.population import MeshPopulation

        d = self.config.data
        people = isinstance(getattr(self.dataset, "population", None), MeshPopulation)
        use = d.engine == "gpu" or (d.engine == "auto" and self.device.type == "cuda"
                                    and people)
        if not use:
            return None
        if not people:
            raise ConfigError("data.engine = 'gpu' needs the synthetic engine's people "
                              "(data.population = 'train' or 'test'), not this dataset")
        if getattr(self, "_engine", None) is None:
            from ..data.synth_gpu import SynthPeopleGPU

            self._engine = SynthPeopleGPU(self.dataset.config, self.device)
        return self._engine

    def _loader(self):
        c = self.config
        acc = c.optim.accumulation
        sampler = StepSampler(len(self.dataset), c.batch_size, self.rank, self.world, c.data.seed,
                              # to the configured steps: a budget's refit may raise c.steps
                              self.step * acc, self.planned_steps * acc,
                              shuffle=c.data.source != "synth",
                              epoch_indexed=getattr(self.dataset, "epoch_indexed", False))
        engine = self._gpu_engine()
        if engine is not None:
            from ..data.synth_gpu import device_batches

            return device_batches(engine, iter(sampler), workers=c.data.workers,
                                  prefetch=c.data.prefetch)
        kw = {}
        if c.data.workers > 0:
            kw = dict(num_workers=c.data.workers, prefetch_factor=c.data.prefetch,
                      persistent_workers=False)
        return DataLoader(self.dataset, batch_sampler=sampler, collate_fn=collate,
                          pin_memory=self.device.type == "cuda", **kw)

    def _to_device(self, batch):
        return {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}

    def run(self, stop_at: Optional[int] = None, stop_after_s: Optional[float] = None) -> int:
        """Train from the current step to ``config.steps`` (or to ``stop_at``, for tests that
        simulate an interruption); returns the step reached.

        stop_after_s: end this call, with a checkpoint, at the first step that ends after this
        many seconds, leaving the schedule as it is: one chunk of a run that a later
        ``Trainer(..., resume=True)`` continues (a GPU lease of a few minutes). Under DDP the
        clock is read at log steps, by rank 0 for every rank.
        """
        if stop_after_s is not None and stop_after_s <= 0:
            raise ValueError(f"stop_after_s must be > 0, got {stop_after_s}")
        c = self.config
        end = c.steps if stop_at is None else min(stop_at, c.steps)
        if self.step >= end:
            return self.step
        self.net.train()
        self._write_config()
        acc = c.optim.accumulation
        # the network compiles on a blank batch before the data starts, the GPU engine's
        # functions at its first paint, while this thread waits for its first batch: after
        # that the painting thread compiles nothing (synth_gpu._Kernels), so no trace there
        # overlaps the network's calls
        S = c.data.crop_size
        self._check_compile(torch.zeros(c.batch_size, 3, S, S, device=self.device))
        it = iter(self._loader())
        bar = self._progress(end)
        sums: Dict[str, torch.Tensor] = {}
        wait = 0.0
        t_log = t_run = self._t_run = time.perf_counter()
        steps_logged = 0
        start, probe = self.step, None  # probe: (step, seconds) where the rate probe began
        planned = self.planned_steps
        while self.step < end:
            self.optimizer.zero_grad(set_to_none=True)
            for a in range(acc):
                t0 = time.perf_counter()
                batch = self._to_device(next(it))
                wait += time.perf_counter() - t0
                sync = a == acc - 1 or self.world == 1
                ctx = self.model.no_sync() if not sync else contextlib.nullcontext()
                with ctx:
                    terms = self.losses(batch)
                    (terms["total"] / acc).backward()
                self._update_bank(terms)
                for k, v in terms.items():
                    if not k.startswith("_"):
                        sums[k] = sums.get(k, 0.0) + v.detach() / acc
            if c.optim.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(self.net.parameters(), c.optim.grad_clip)
            self.optimizer.step()
            self.scheduler.step()
            self.step += 1
            steps_logged += 1
            if c.time_budget_s > 0:
                now = time.perf_counter() - t_run
                if self.step == start + BUDGET_SKIP:
                    probe = (self.step, now)
                elif probe is not None and (self.step == probe[0] + BUDGET_PROBE or (
                        self.step > probe[0] + BUDGET_PROBE and self.step % c.log_every == 0)):
                    rate = (self.step - probe[0]) / max(now - probe[1], 1e-9)
                    end = self._fit_budget(planned, stop_at, self.train_seconds + now, rate)
                c = self.config
                if bar is not None and bar.total != end:
                    bar.total = end
                    bar.refresh()
            if stop_after_s is not None and self.step < end and self._past(
                    time.perf_counter() - t_run >= stop_after_s, self.step % c.log_every == 0):
                end = self.step  # this chunk ends here: log and checkpoint below
            if self.step < end and self._past(self.stop.requested, self.step % c.log_every == 0):
                end = self.step  # interrupted: log and checkpoint below
            if self.step % c.log_every == 0 or self.step == end:
                elapsed = time.perf_counter() - t_log
                self._log(sums, steps_logged, elapsed, wait, bar,
                          turn_deg=float(mean_turn_deg(*terms["_turn"])))
                sums, wait, steps_logged, t_log = {}, 0.0, 0, time.perf_counter()
            if self.step % c.checkpoint_every == 0 or self.step == end:
                self.save()
        self.train_seconds += time.perf_counter() - t_run
        self._t_run = None
        if bar is not None:
            bar.close()
        return self.step

    def _past(self, late: bool, log_step: bool) -> bool:
        """Whether the chunk's time is up: this process's clock alone, or under DDP rank 0's,
        broadcast at log steps (every rank must stop at the same step)."""
        if self.world == 1:
            return late
        if not log_step:
            return False
        t = torch.tensor([int(late)], device=self.device)
        dist.broadcast(t, 0)
        return bool(t.item())

    def _fit_budget(self, planned: int, stop_at: Optional[int], elapsed: float,
                    rate: float) -> int:
        """Set ``config.steps`` to the steps that fit in what is left of the time budget at
        ``rate`` steps/s, at most ``planned``; rank 0 decides for every rank. Returns the new
        end of the loop."""
        c = self.config
        fit = self.step + int(max(c.time_budget_s - elapsed, 0.0) * rate * BUDGET_MARGIN)
        if self.world > 1:
            t = torch.tensor([fit], device=self.device)
            dist.broadcast(t, 0)
            fit = int(t.item())
        fit = min(max(fit, self.step), planned)
        end = fit if stop_at is None else min(stop_at, fit)
        if fit == c.steps:
            return end
        self.config = dataclasses.replace(c, steps=fit)
        self._write_config()
        # a few percent either way is the rate's noise: say the first plan, then a plan that has
        # moved more than that from the last one said (the plan drifts a little at every log)
        said = self._budget_said
        if self.rank == 0 and (said is None or abs(fit - said) > 0.05 * fit):
            self._budget_said = fit
            msg = (f"time budget {c.time_budget_s:.0f} s: {rate:.2f} steps/s, "
                   f"training to step {fit} of {planned}")
            if self.show_progress:
                from tqdm import tqdm
                tqdm.write(msg)
            else:
                print(msg, flush=True)
        return end

    @torch.no_grad()
    def _update_bank(self, terms) -> None:
        if "_sums" in terms:
            self.bank.update_from_sums(*terms["_sums"])
        else:
            self.bank.update_from_labels(terms["_features"], terms["_ids"])
        bg_x, bg_ok = terms["_bg"]
        self.bank.enqueue(bg_x, bg_ok)

    # ------------------------------------------------------------------ logging

    def _progress(self, end: int):
        if not self.show_progress:
            return None
        from tqdm import tqdm
        return tqdm(total=end, initial=self.step, desc="nbf train", unit="step", dynamic_ncols=True)

    def _log(self, sums, n: int, elapsed: float, wait: float, bar, turn_deg: float) -> None:
        if self.rank != 0:
            return
        c = self.config
        images = n * c.batch_size * c.optim.accumulation * self.world
        rec = {"step": self.step, "images": self.step * c.batch_size * c.optim.accumulation
               * self.world, "lr": self.scheduler.get_last_lr()[0],
               **{k: float(v) / n for k, v in sums.items()}, "turn_deg": turn_deg,
               "images_per_s": images / max(elapsed, 1e-9),
               "data_wait_share": wait / max(elapsed, 1e-9),
               "compiled": self._compiled is not None, "time": time.time()}
        self.history.append(rec)
        with open(self.out / "log.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        if bar is not None:
            bar.update(self.step - bar.n)
            bar.set_postfix(loss=f"{rec['total']:.3g}", con=f"{rec.get('contrastive', 0):.3g}",
                            turn=f"{turn_deg:.0f}",
                            img_s=f"{rec['images_per_s']:.1f}", wait=f"{rec['data_wait_share']:.0%}")
        self._tensorboard(rec)

    def _tensorboard(self, rec) -> None:
        if self._tb is None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except Exception:  # tensorboard not installed
                self._tb = False
                return
            self._tb = SummaryWriter(str(self.out / "tb"))
        if self._tb:
            for k, v in rec.items():
                if k not in ("step", "images", "time"):
                    self._tb.add_scalar(k, v, rec["step"])

    def _write_config(self) -> None:
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(json.dumps(config_to_dict(self.config), indent=2))

    # ------------------------------------------------------------------ checkpoints

    def state(self) -> dict:
        rngs = [{"global": rng_state(), "sample": self.sample_gen.get_state()}]
        if self.world > 1:
            rngs = [None] * self.world
            dist.all_gather_object(rngs, {"global": rng_state(),
                                          "sample": self.sample_gen.get_state()})
        seconds = self.train_seconds
        if self._t_run is not None:
            seconds += time.perf_counter() - self._t_run
        return {"config": config_to_dict(self.config), "step": self.step,
                "train_seconds": seconds, "world_size": self.world, "model": self.net.state_dict(),
                "bank": self.bank.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "rng": rngs}

    def save(self) -> None:
        state = self.state()  # a collective under DDP: every rank takes part
        if self.rank == 0:
            save_checkpoint(self.out / "last.ckpt", state)
            if self.config.keep_checkpoints > 0:
                save_checkpoint(self.out / f"step_{self.step:07d}.ckpt", state)
                old = sorted(self.out.glob("step_*.ckpt"))[:-self.config.keep_checkpoints]
                for p in old:
                    p.unlink()
            if self.history:
                draw_loss_curve(self._read_log(), self.out / "loss_curve.png")
        if self.world > 1:
            dist.barrier()

    def _read_log(self) -> list:
        path = self.out / "log.jsonl"
        return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]

    def _init_from(self, name: str) -> None:
        """Network and bank from a pretrained file (config.init); every rank reads the same
        file, so DDP starts from one set of weights."""
        from ..model.net import PRETRAINED_PATH, read_pretrained

        path = PRETRAINED_PATH if name == "shipped" else Path(name)
        try:
            blob = read_pretrained(path)
        except FileNotFoundError:
            raise FileNotFoundError(f"init: no pretrained network file at {path}") from None
        except ValueError as err:  # read, but not a pretrained network file
            raise CheckpointError(f"init: {err}") from None
        except Exception as err:  # a truncated or foreign file: name it
            raise CheckpointError(f"init: {path} is not readable: {err}") from None
        mine = config_to_dict(self.config)
        diff = {**_config_diff({k: v for k, v in _with_net_defaults(blob["net_config"]).items()
                                if k != "backbone_weights"},
                               {k: v for k, v in mine["model"].items()
                                if k != "backbone_weights"}, "model."),
                **_config_diff(blob["nbv"], mine["nbv"], "nbv.")}
        # another orientation scheme with as many bins: the network still starts from the file;
        # the bank's rows of a kernel start at their mean (the kernel without its old bins)
        rebin = diff.pop("nbv.orientation_scheme", None) is not None
        if diff:
            raise CheckpointError(f"init: {path} has another architecture or NBV: "
                                  + "; ".join(f"{k}: {a!r} (file) vs {b!r} (config)"
                                              for k, (a, b) in sorted(diff.items())[:8]))
        try:
            self.net.load_state_dict(blob["net"], strict=True)
            bank = dict(blob["bank"])
            if rebin:
                f = bank["features"]
                bank["features"] = F.normalize(f.float().mean(1, keepdim=True), dim=-1
                                               ).expand_as(f).to(f.dtype).contiguous()
            self.bank.load_state_dict(bank, strict=True)
        except (RuntimeError, KeyError) as err:
            raise CheckpointError(f"init: {path} does not fit this model: {err}") from None
        self.bank.to(self.device)
        # the synthetic engine's sample i is a function of (data.seed, i) alone, and every run
        # reads from sample 0: the same seed and people give the file's training crops again
        was = (blob.get("train_config") or {}).get("data") or {}
        d = self.config.data
        if self.rank == 0 and d.source == "synth" and was.get("source") == "synth" \
                and was.get("population") == d.population and was.get("seed") == d.seed:
            warnings.warn(f"nbf train: {path} was trained on data seed {d.seed} of the "
                          f"{d.population!r} population, which this run reads again from its "
                          "first sample; set data.seed for new samples", RuntimeWarning,
                          stacklevel=2)

    def _resume(self, path: Path) -> None:
        state = load_checkpoint(path)
        old = _with_config_defaults(state["config"])
        diff = _config_diff(old, config_to_dict(self.config))
        bad = sorted(k for k in diff if k not in RESUMABLE_CHANGES)
        if bad:
            raise CheckpointError(f"checkpoint {path} was trained with another configuration: "
                                  + "; ".join(f"{k}: {diff[k][0]!r} → {diff[k][1]!r}" for k in bad[:8]))
        if state["world_size"] != self.world:
            raise CheckpointError(f"checkpoint {path} was written by {state['world_size']} "
                                  f"process(es), this run has {self.world}: an exact resume "
                                  "needs the same number")
        try:
            self.net.load_state_dict(state["model"], strict=True)
            self.bank.load_state_dict(state["bank"], strict=True)
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
        except (RuntimeError, ValueError, KeyError) as err:
            raise CheckpointError(f"checkpoint {path} does not fit this model: {err}") from None
        self.bank.to(self.device)
        mine = state["rng"][self.rank]
        set_rng_state(mine["global"])
        try:
            self.sample_gen.set_state(mine["sample"])
        except RuntimeError:  # a state of another device's generator: a new stream, seeded
            step = int(state["step"])
            self.sample_gen.manual_seed(
                self.config.seed * 7919 + 1 + self.rank + RESEED_STRIDE * step)
            if self.rank == 0:
                warnings.warn(f"nbf train: {path}'s background-sampling state is another "
                              f"device's; sampling resumes at step {step} on a new stream",
                              RuntimeWarning, stacklevel=2)
        self.step = int(state["step"])
        self.train_seconds = float(state.get("train_seconds", 0.0))
        # a run whose budget shrank its steps goes on with that schedule (the next rate probe
        # refits it to what is left of the budget) rather than jump back to the configured one
        old_steps = int(state["config"].get("steps", self.config.steps))
        if self.config.time_budget_s > 0 and old_steps < self.config.steps:
            self.config = dataclasses.replace(self.config, steps=old_steps)
        if self.rank == 0 and (self.out / "log.jsonl").is_file():
            self.history = [r for r in self._read_log() if r["step"] <= self.step]
            # a run killed between a log line and its next checkpoint logged steps it will now
            # train again: drop them from the file too, so that its steps stay increasing
            tmp = self.out / "log.jsonl.tmp"
            tmp.write_text("".join(json.dumps(r) + "\n" for r in self.history))
            os.replace(tmp, self.out / "log.jsonl")

    def close(self) -> None:
        if self._tb:
            self._tb.close()


def _compiled_forward(model: torch.nn.Module, enabled: bool):
    """``torch.compile(model)`` (static shapes: a run's batches all have one shape), or None
    when not enabled. Compiling is lazy; :meth:`Trainer.forward` handles a failure."""
    if not enabled:
        return None
    return torch.compile(model, dynamic=False)


def _with_net_defaults(model: dict) -> dict:
    """A file's architecture with the NetConfig fields it predates at their defaults (which
    are what it was built with: a field is added with the old behaviour as its default)."""
    return {**config_to_dict(NetConfig()), **model}


def _with_config_defaults(config: dict) -> dict:
    """A checkpoint's configuration with the TrainConfig fields it predates at their defaults
    (as for the network's fields: a field is added with the old behaviour as its default)."""
    def merge(default: dict, given: dict) -> dict:
        out = dict(default)
        for k, v in given.items():
            out[k] = merge(default[k], v) if isinstance(v, dict) and isinstance(
                default.get(k), dict) else v
        return out
    return merge(config_to_dict(TrainConfig()), config)


def _config_diff(old: dict, new: dict, prefix: str = "") -> Dict[str, tuple]:
    out = {}
    for k in set(old) | set(new):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out.update(_config_diff(a, b, prefix + k + "."))
        elif a != b:
            out[prefix + k] = (a, b)
    return out


@torch.no_grad()
def mean_turn_deg(joints: torch.Tensor, smpl_joints3d: torch.Tensor,
                  has_smpl_joints: torch.Tensor) -> torch.Tensor:
    """Logged, not a loss: by how many degrees the predicted skeletons (joints [B, 24, 3]) are
    turned as a whole from the truth, the error PA-MPJPE forgives; mean over the samples with
    SMPL joints (0 when none has them)."""
    turn = procrustes_rotation_deg(joints.float(), smpl_joints3d[..., :3].float())
    has = has_smpl_joints.to(turn)
    return (turn * has).sum() / has.sum().clamp_min(1)


def train(config: TrainConfig, out_dir, resume: bool = False, show_progress: bool = True,
          dataset: Optional[Dataset] = None, stop_after_s: Optional[float] = None) -> Trainer:
    """Build a Trainer, run it to ``config.steps`` (or for ``stop_after_s`` seconds, see
    :meth:`Trainer.run`), return it (the ``nbf train`` command)."""
    trainer = Trainer(config, out_dir, resume=resume, dataset=dataset,
                      show_progress=show_progress)
    try:
        with trainer.stop:  # trainer.stop.signal then names what interrupted the run
            trainer.run(stop_after_s=stop_after_s)
    finally:
        trainer.close()
    return trainer
