"""Losses against independent formulas; the config files."""

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from nbf.train import TrainConfig, load_config
from nbf.train.losses import (background_classification_loss, contrastive_loss, halo_map,
                              nearest_repulsion_loss, project_weak_perspective, repulsion_loss)


def test_contrastive_matches_the_formula():
    g = torch.Generator().manual_seed(0)
    N, O, D, M = 4, 2, 5, 3
    rows = F.normalize(torch.randn(N * O, D, generator=g), dim=1)
    bg = F.normalize(torch.randn(M, D, generator=g), dim=1)
    q = F.normalize(torch.randn(3, D, generator=g), dim=1)
    target = torch.tensor([1, 4, 7])  # (kernel 0, o 1), (kernel 2, o 0), (kernel 3, o 1)
    adj = torch.zeros(N, N, dtype=torch.bool)
    adj[0, 1] = adj[1, 0] = adj[2, 3] = adj[3, 2] = True
    got = contrastive_loss(q, target, rows, bg, adj, O, temperature=0.07, background_weight=0.005)
    Q, R, B = q.double().numpy(), rows.double().numpy(), bg.double().numpy()
    losses = []
    for i, t in enumerate(target.tolist()):
        k = t // O
        allowed = [r for r in range(N * O) if not adj[k, r // O]]  # own kernel's rows stay
        num = math.exp(Q[i] @ R[t] / 0.07)
        den = sum(math.exp(Q[i] @ R[r] / 0.07) for r in allowed)
        den += 0.005 * sum(math.exp(Q[i] @ B[m] / 0.07) for m in range(M))
        losses.append(-math.log(num / den))
    assert got.item() == pytest.approx(np.mean(losses), rel=1e-5)  # float32 logits up to 1/0.07


def test_repulsion_is_mean_cosine():
    x = torch.tensor([[1.0, 0.0], [0.0, 2.0], [9.0, 9.0]])
    rows = torch.tensor([[1.0, 0.0], [0.0, -1.0]])
    got = repulsion_loss(x, torch.tensor([True, True, False]), rows)
    assert got.item() == pytest.approx((1 + 0 + 0 - 1) / 4)


def test_weak_perspective_is_the_perspective_camera():
    # a point at X in the body frame, camera (s, tx, ty): t_z = 2 f / (S s) with f = 5000 at
    # S = 320; pixel u = f (X + tx) / (Z + tz) + (S - 1) / 2, returned as (u - c) / (S / 2)
    X = torch.tensor([[[0.3, -0.5, 0.2]]])
    cam = torch.tensor([[0.8, 0.1, -0.05]])
    tz = 2 * 5000 / (320 * 0.8)
    u = 5000 * (0.3 + 0.1) / (0.2 + tz) + 159.5
    v = 5000 * (-0.5 - 0.05) / (0.2 + tz) + 159.5
    got = project_weak_perspective(X, cam)[0, 0]
    assert got.tolist() == pytest.approx([(u - 159.5) / 160, (v - 159.5) / 160], rel=1e-5)


def test_config_files(tmp_path):
    (tmp_path / "a.toml").write_text('steps = 7\n[optim]\nlr = 1\n[model]\ndecoder_channels = [8, 8, 8]\n')
    cfg = load_config(tmp_path / "a.toml")
    assert cfg.steps == 7 and cfg.optim.lr == 1.0 and cfg.model.decoder_channels == (8, 8, 8)
    assert cfg.loss.temperature == 0.07 and cfg.loss.joints3d == 300.0  # defaults kept
    (tmp_path / "b.json").write_text(json.dumps({"optim": {"lrr": 1}}))
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['optim.lrr'\]"):
        load_config(tmp_path / "b.json")
    (tmp_path / "c.json").write_text(json.dumps({"steps": "10"}))
    with pytest.raises(ValueError, match="steps must be int"):
        load_config(tmp_path / "c.json")
    (tmp_path / "d.json").write_text(json.dumps({"optim": {"schedule": "linear"}}))
    with pytest.raises(ValueError, match="optim.schedule must be one of"):
        load_config(tmp_path / "d.json")
    (tmp_path / "e.json").write_text(json.dumps({"loss": {"repulsion_form": "max"}}))
    with pytest.raises(ValueError, match="loss.repulsion_form must be one of"):
        load_config(tmp_path / "e.json")
    assert TrainConfig().batch_size == 64


def test_step_sampler_streams():
    from nbf.train.data import StepSampler

    # 2 ranks x batch 2 over a 5-row table: positions 4t + 2r …, one permutation per epoch
    a = list(StepSampler(5, 2, 0, 2, seed=3, start_step=0, end_step=3, shuffle=True))
    b = list(StepSampler(5, 2, 1, 2, seed=3, start_step=0, end_step=3, shuffle=True))
    stream = [i for s in range(3) for i in a[s] + b[s]]
    assert sorted(stream[:5]) == list(range(5)) and sorted(stream[5:10]) == list(range(5))
    resumed = list(StepSampler(5, 2, 1, 2, seed=3, start_step=2, end_step=3, shuffle=True))
    assert resumed == b[2:]
    enc = list(StepSampler(5, 2, 0, 1, seed=3, start_step=0, end_step=4, shuffle=False,
                           epoch_indexed=True))
    assert enc[2] == [4, 5]  # row 4 of epoch 0, then row 0 of epoch 1 (5 = 1·5 + 0)


def test_nearest_repulsion_is_a_soft_maximum_over_the_rows():
    x = torch.tensor([[3.0, 4.0], [0.0, 1.0], [7.0, 7.0]])
    rows = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    got = nearest_repulsion_loss(x, torch.tensor([True, True, False]), rows, temperature=0.1)
    # hand-computed: the cosines of (0.6, 0.8) are 0.6, 0.8, -0.6; of (0, 1) 0, 1, 0
    soft = [0.1 * math.log(sum(math.exp(c / 0.1) for c in cs))
            for cs in ((0.6, 0.8, -0.6), (0.0, 1.0, 0.0))]
    assert got.item() == pytest.approx(np.mean(soft), rel=1e-5)
    # at a low temperature it is the best row's cosine, the mean's blind spot
    cold = nearest_repulsion_loss(x[:1], torch.tensor([True]), rows, temperature=1e-3)
    assert cold.item() == pytest.approx(0.8, abs=1e-3)
    assert nearest_repulsion_loss(x, torch.zeros(3, dtype=torch.bool), rows).item() == 0.0


def test_background_classification_is_the_fitters_decision_as_a_cross_entropy():
    x = torch.tensor([[3.0, 4.0], [0.0, 1.0], [7.0, 7.0]])
    rows = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    b = torch.tensor([0.0, -1.0])
    got = background_classification_loss(x, torch.tensor([True, True, False]), rows, b, 0.1)
    # hand-computed cosines to (b, rows): of (0.6, 0.8) -0.8, 0.6, 0.8, -0.6; of (0, 1) -1, 0, 1, 0
    ce = [0.1 * (math.log(sum(math.exp(c / 0.1) for c in cs)) - cs[0] / 0.1)
          for cs in ((-0.8, 0.6, 0.8, -0.6), (-1.0, 0.0, 1.0, 0.0))]
    assert got.item() == pytest.approx(np.mean(ce), rel=1e-5)
    # a feature the background model already wins by 10 τ has (almost) no loss left, where
    # the nearest repulsion would keep pushing it away from the rows
    far = torch.tensor([[0.0, -1.0]])
    assert background_classification_loss(far, torch.tensor([True]), rows, b, 0.1).item() < 1e-4
    x.requires_grad_(True)
    background_classification_loss(x, torch.tensor([True, False, False]), rows, b, 0.1).backward()
    # the gradient step (−grad) turns (0.6, 0.8) towards b = (0, −1), away from row (0, 1)
    assert x.grad[0, 1] > 0 and x.grad[1:].abs().sum() == 0
    none = torch.zeros(3, dtype=torch.bool)
    assert background_classification_loss(x, none, rows, b).item() == 0.0


def test_halo_is_the_background_ring_around_the_person():
    km = torch.full((1, 9, 9), -1)
    km[0, 4, 4] = 7  # a one-pixel person
    halo = halo_map(km, 2)
    assert halo.sum() == 5 * 5 - 1 and not halo[0, 4, 4]
    assert halo[0, 2:7, 2:7].sum() == 24 and not halo[0, 1].any() and not halo[0, :, 7].any()
