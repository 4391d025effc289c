"""A tiny training run on one batch lowers the contrastive loss and raises kernel
identification on that batch, and fits the bodies' global orientation; ``nbf train`` is
registered."""

import dataclasses
import json
import math
import warnings

import pytest
import torch

from nbf.body.rotations import rot6d_to_matrix
from nbf.cli import build_parser
from nbf.eval import procrustes_rotation_deg
from nbf.model import kernel_identification
from nbf.model.unet import OUTPUT_STRIDE
from nbf.train import Trainer
from nbf.train.config import OptimSettings
from nbf.train.data import collate
from nbf.train.labels import batch_labels
from train_fixtures import CachedSamples, tiny_config

warnings.filterwarnings("ignore", category=RuntimeWarning)
STEPS = 12


def _accuracy(tr: Trainer, batch) -> float:
    # train-mode BatchNorm (batch statistics), as in the steps: a dozen steps barely move the
    # running statistics that eval mode would use
    with torch.no_grad():
        f = tr.net(batch["image"]).features
    lab = batch_labels(tr.nbv, batch, f.shape[-2:], OUTPUT_STRIDE)
    return kernel_identification(f, lab.kernel_map, lab.orientation_map, lab.occluded_map,
                                 tr.bank.features, tr.adjacency)["top1_kernel"]


def test_tiny_run_learns_its_batch(tmp_path):
    torch.manual_seed(0)
    cfg = tiny_config(crop=64, optim=OptimSettings(lr=3e-3, warmup_steps=0, schedule="constant"))
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, feature_dim=16))
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(64, 2), show_progress=False)
    batch = collate([tr.dataset[0], tr.dataset[1]])
    tr._update_bank(tr.losses(batch))  # the bank first holds the batch's own statistics
    first = tr.losses(batch)["contrastive"].item()
    acc0 = _accuracy(tr, batch)
    for _ in range(STEPS):
        tr.optimizer.zero_grad()
        terms = tr.losses(batch)
        terms["total"].backward()
        tr.optimizer.step()
        tr._update_bank(terms)
    last = tr.losses(batch)["contrastive"].item()
    acc1 = _accuracy(tr, batch)
    print(f"contrastive {first:.3f} -> {last:.3f}, top-1 kernel {acc0:.3f} -> {acc1:.3f}")
    assert last < 0.8 * first, (first, last)
    assert acc1 > acc0 + 0.1, (acc0, acc1)


def test_the_halo_repulsion_option_feeds_the_term_and_keeps_the_queue(tmp_path, monkeypatch):
    import nbf.train.trainer as T
    from nbf.train.losses import halo_map, nearest_repulsion_loss
    cfg = tiny_config(crop=64)
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(
        cfg.loss, repulsion_form="nearest", repulsion_halo_per_image=5))
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(64, 2), show_progress=False)
    batch = collate([tr.dataset[0], tr.dataset[1]])
    maps, seen = [], {}
    real_sample = T.sample_background

    def sample(features, kernel_map, per_image, gen):
        maps.append((kernel_map.clone(), per_image))
        return real_sample(features, kernel_map, per_image, gen)

    def nearest(x, valid, rows, temperature):
        seen.update(n=x.shape[0], value=nearest_repulsion_loss(x, valid, rows, temperature))
        return seen["value"]

    monkeypatch.setattr(T, "sample_background", sample)
    monkeypatch.setattr(T.L, "nearest_repulsion_loss", nearest)
    terms = tr.losses(batch)
    (km, n_bg), (hmap, n_halo) = maps
    assert n_bg == cfg.loss.background_per_image and n_halo == 5
    # the second draw is from exactly the halo of the labels' person
    assert torch.equal(hmap < 0, halo_map(km, cfg.loss.repulsion_halo_px)) and (hmap < 0).any()
    # the queue still gets only the release's samples; the term sees both sets
    assert terms["_bg"][0].shape[0] == 2 * n_bg and seen["n"] == 2 * (n_bg + n_halo)
    assert terms["repulsion"] is seen["value"]


def test_the_classify_form_scores_against_the_banks_background_model(tmp_path, monkeypatch):
    import nbf.train.trainer as T
    from nbf.train.losses import background_classification_loss
    cfg = tiny_config(crop=64)
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(
        cfg.loss, repulsion_form="classify", repulsion_halo_per_image=3))
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(64, 2), show_progress=False)
    batch = collate([tr.dataset[0], tr.dataset[1]])
    seen = {}

    def classify(x, valid, rows, model, temperature):
        seen.update(n=x.shape[0], model=model.clone(), tau=temperature,
                    value=background_classification_loss(x, valid, rows, model, temperature))
        return seen["value"]

    monkeypatch.setattr(T.L, "background_classification_loss", classify)
    terms = tr.losses(batch)
    # the fitter's background model (bank.background_feature()), the halo samples included
    assert torch.equal(seen["model"], tr.bank.background_feature())
    assert seen["n"] == 2 * (cfg.loss.background_per_image + 3)
    assert seen["tau"] == cfg.loss.temperature and terms["repulsion"] is seen["value"]
    assert terms["total"].requires_grad


def test_tiny_run_fits_the_global_orientation_of_its_batch(tmp_path):
    # The CPU-trained network predicts one facing direction for every image
    # (experiments/notes/eval.md); this checks that the regression terms can turn the head's
    # global orientation at all (gradient path, 6D parametrisation, label frames agreeing) on
    # eight memorised images.
    torch.manual_seed(0)
    n = 8
    cfg = tiny_config(crop=64, batch_size=n,
                      optim=OptimSettings(lr=3e-3, warmup_steps=0, schedule="constant"))
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(64, n), show_progress=False)
    batch = collate([tr.dataset[i] for i in range(n)])

    def turn():  # degrees by which each predicted skeleton is turned from the truth
        with torch.no_grad():
            out = tr.model(batch["image"])
            rot = rot6d_to_matrix(out.pose6d)
            joints = tr.nbv(betas=out.betas, global_orient=rot[:, 0], body_pose=rot[:, 1:]).joints
        return procrustes_rotation_deg(joints, batch["smpl_joints3d"][..., :3].float())

    before = turn()
    for _ in range(30):
        tr.optimizer.zero_grad()
        tr.losses(batch)["total"].backward()
        tr.optimizer.step()
    after = turn()
    print(f"turn median {before.median():.1f} -> {after.median():.1f}, max {after.max():.1f}")
    # yaw over the full circle: an untrained head is ~100° off; 30 steps bring every image
    # within ~12° (measured), so 25° leaves room for other CPUs' float order
    assert before.median() > 60
    assert after.max() < 25, after
    # the trainer logs the same angle (mean over the batch) as turn_deg: one more step over
    # the same eight images, logged before its update; same forward pass in train mode, so
    # only float32 summation order differs
    tr.run(stop_at=tr.step + 1)
    logged = tr.history[-1]["turn_deg"]
    assert abs(logged - after.mean().item()) < 1e-3, (logged, after.mean())


def test_train_command_is_registered():
    args = build_parser().parse_args(["train", "--config", "x.toml", "--resume", "--out", "d"])
    assert args.command == "train" and args.resume and args.out == "d"
    assert build_parser().parse_args(["train", "--init", "shipped"]).init == "shipped"


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_steps_and_bf16_forward(tmp_path):
    cfg = dataclasses.replace(tiny_config(crop=64, steps=2), device="cuda", amp=True)
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(64, 4), show_progress=False)
    tr.run()
    out = tr.net(collate([tr.dataset[0]])["image"].cuda())
    assert out.features.dtype == torch.float32 and out.pose6d.dtype == torch.float32
    # bf16 convolutions, float32 normalisation: unit to float32 rounding
    assert torch.allclose(out.features.norm(dim=1), torch.ones_like(out.features[:, 0]), atol=1e-4)
    rec = [json.loads(r) for r in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert len(rec) == 2 and all(math.isfinite(r["total"]) for r in rec)


def test_time_budget_shrinks_the_schedule(tmp_path, monkeypatch):
    """A run given a time budget trains to the step that fits, ends its cosine there and leaves
    a checkpoint of that step. The clock is simulated (0.25 s a reading), so the steps the rate
    probe sees are deterministic and the test does not depend on this machine's speed."""
    import nbf.train.trainer as T

    clock = {"t": 0.0}

    def fake_perf_counter():
        clock["t"] += 0.25
        return clock["t"]

    monkeypatch.setattr(T, "BUDGET_SKIP", 2)
    monkeypatch.setattr(T, "BUDGET_PROBE", 3)
    monkeypatch.setattr(T.time, "perf_counter", fake_perf_counter)
    cfg = tiny_config(steps=1000, checkpoint_every=1000, time_budget_s=30.0,
                      optim=OptimSettings(lr=1e-3, warmup_steps=2, schedule="cosine"))
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(32, 2), show_progress=False)
    reached = tr.run()
    assert 5 < reached < 1000, reached
    assert clock["t"] <= 30.0 + 1.0, clock["t"]  # the last step may start just inside the budget
    assert tr.config.steps == reached
    assert json.loads((tmp_path / "config.json").read_text())["steps"] == reached
    # the cosine reached its end: lr · min_lr_ratio at the last step
    assert tr.scheduler.get_last_lr()[0] == pytest.approx(1e-3 * tr.config.optim.min_lr_ratio)
    from nbf.train.checkpoint import load_checkpoint
    assert load_checkpoint(tmp_path / "last.ckpt")["step"] == reached
    # a resumption with the original config and no budget is accepted (steps may change)
    more = Trainer(dataclasses.replace(cfg, time_budget_s=0.0), tmp_path, resume=True,
                   dataset=CachedSamples(32, 2), show_progress=False)
    assert more.step == reached


def test_time_budget_reports_a_plan_that_drifts(tmp_path, capsys):
    """The budget message names the first plan and then any plan more than 5 % from the last
    one it named, also when the plan moves by less than that at each re-fit."""
    cfg = tiny_config(steps=1000, checkpoint_every=1000, time_budget_s=100.0)
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(4, 2), show_progress=False)
    # at step 0 with nothing spent, the plan is 100 s · rate · BUDGET_MARGIN (0.95) steps
    plans = [tr._fit_budget(1000, None, 0.0, rate) for rate in (4.0, 4.08, 4.16, 4.24)]
    assert plans == [380, 387, 395, 402]
    said = [line for line in capsys.readouterr().out.splitlines() if "time budget" in line]
    # 387 and 395 are within 5 % of 380; 402 is 5.5 % from it
    assert [line.split("training to step ")[1] for line in said] == ["380 of 1000", "402 of 1000"]
    assert tr.config.steps == 402


def test_a_budgeted_run_in_chunks_spends_one_budget(tmp_path, monkeypatch):
    """--stop-after ends a chunk, checkpointed, with the schedule untouched; the resumed chunk
    refits the steps to what is left of the whole run's budget and ends the cosine there. The
    clock is simulated as above (0.25 s a reading)."""
    import nbf.train.trainer as T
    from nbf.train.checkpoint import load_checkpoint

    clock = {"t": 0.0}

    def fake_perf_counter():
        clock["t"] += 0.25
        return clock["t"]

    monkeypatch.setattr(T, "BUDGET_SKIP", 2)
    monkeypatch.setattr(T, "BUDGET_PROBE", 3)
    monkeypatch.setattr(T.time, "perf_counter", fake_perf_counter)
    cfg = tiny_config(steps=1000, checkpoint_every=1000, time_budget_s=30.0,
                      optim=OptimSettings(lr=1e-3, warmup_steps=2, schedule="cosine"))
    first = Trainer(cfg, tmp_path, dataset=CachedSamples(32, 2), show_progress=False)
    t0 = clock["t"]
    stopped = first.run(stop_after_s=10.0)
    chunk1 = clock["t"] - t0
    planned = first.config.steps
    assert 5 < stopped < planned < 1000, (stopped, planned)
    # ends at the first step past 10 s: a step here costs a few readings, well under 2 s
    assert 10.0 <= chunk1 < 12.0, chunk1
    assert first.scheduler.get_last_lr()[0] > 2 * 1e-3 * cfg.optim.min_lr_ratio  # not ended
    state = load_checkpoint(tmp_path / "last.ckpt")
    assert state["step"] == stopped
    assert 9.0 < state["train_seconds"] <= chunk1, state["train_seconds"]

    second = Trainer(cfg, tmp_path, resume=True, dataset=CachedSamples(32, 2),
                     show_progress=False)
    # the shrunk schedule goes on (the configured 1000 steps would jump the learning rate up)
    assert second.step == stopped and second.config.steps == planned
    assert second.train_seconds == pytest.approx(state["train_seconds"])
    t1 = clock["t"]
    reached = second.run()
    chunk2 = clock["t"] - t1
    assert reached == second.config.steps and reached > stopped
    # both chunks together stay within the one budget (the last step may start just inside)
    assert state["train_seconds"] + chunk2 <= 30.0 + 1.0, (state["train_seconds"], chunk2)
    assert second.scheduler.get_last_lr()[0] == pytest.approx(1e-3 * cfg.optim.min_lr_ratio)
    assert load_checkpoint(tmp_path / "last.ckpt")["step"] == reached
    with pytest.raises(ValueError, match="stop_after_s"):
        Trainer(dataclasses.replace(cfg, time_budget_s=0.0, steps=reached + 5), tmp_path,
                resume=True, dataset=CachedSamples(32, 2), show_progress=False
                ).run(stop_after_s=0.0)


def test_time_budget_and_stop_after_flags():
    args = build_parser().parse_args(["train", "--time-budget", "90", "--stop-after", "40"])
    assert args.time_budget == 90.0 and args.stop_after == 40.0
    assert build_parser().parse_args(["train"]).stop_after is None
