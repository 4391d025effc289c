"""The loss options for the left/right confusion and the person's outline: the mirror limb's
rows as hard negatives, and the foreground / background term. Both off by default."""

import math
import warnings

import pytest
import torch
import torch.nn.functional as F

from nbf.nbv.limbs import LIMB_FLIP_PERMUTATION
from nbf.train import Trainer
from nbf.train import losses as L
from nbf.train.config import LossSettings, TrainConfig

from train_fixtures import CachedSamples, tiny_config

warnings.filterwarnings("ignore", message="nbf.model: torchvision does not import")


def test_mirror_mask_pairs_sided_limbs_and_leaves_the_torso_alone():
    limb = torch.tensor([0, 1, 2, 2, 5, 6, 0])
    m = L.mirror_limb_mask(limb)
    for i in range(len(limb)):
        for j in range(len(limb)):
            own = int(limb[i])
            want = LIMB_FLIP_PERMUTATION[own] != own and int(limb[j]) == LIMB_FLIP_PERMUTATION[own]
            assert bool(m[i, j]) == want, (i, j)
    assert not m[0].any() and not m[6].any()  # the torso is its own mirror
    assert m[1, 2] and m[1, 3] and m[2, 1] and m[4, 5] and not m[1, 4]


def _reference_ce(q, target, rows, bg, adjacency, O, tau, w_bg, mirror, w):
    """The weighted softmax written out per query: Σ over allowed rows of weight · exp."""
    out = []
    for i in range(q.shape[0]):
        k = int(target[i]) // O
        num = math.exp(float(q[i] @ rows[target[i]]) / tau)
        den = 0.0
        for r in range(rows.shape[0]):
            if adjacency[k, r // O]:
                continue
            weight = w if mirror[k, r // O] else 1.0
            den += weight * math.exp(float(q[i] @ rows[r]) / tau)
        den += sum(w_bg * math.exp(float(q[i] @ b) / tau) for b in bg)
        out.append(-math.log(num / den))
    return sum(out) / len(out)


@pytest.mark.parametrize("w", [1.0, 4.0])
def test_mirror_rows_weigh_w_times_in_the_softmax(w):
    torch.manual_seed(0)
    N, O, D = 6, 2, 5
    rows = F.normalize(torch.randn(N * O, D, dtype=torch.float64), dim=-1)
    bg = F.normalize(torch.randn(3, D, dtype=torch.float64), dim=-1)
    q = F.normalize(torch.randn(4, D, dtype=torch.float64), dim=-1)
    target = torch.tensor([0, 3, 5, 10])
    adjacency = torch.zeros(N, N, dtype=torch.bool)
    adjacency[0, 1] = adjacency[1, 0] = True
    mirror = L.mirror_limb_mask(torch.tensor([1, 1, 2, 2, 0, 0]))
    got = L.contrastive_loss(q, target, rows, bg, adjacency, O, 0.1, 0.01, mirror, w)
    want = _reference_ce(q, target, rows, bg, adjacency, O, 0.1, 0.01, mirror, w)
    assert abs(float(got) - want) < 1e-10  # float64 both ways
    if w == 1.0:
        plain = L.contrastive_loss(q, target, rows, bg, adjacency, O, 0.1, 0.01)
        assert torch.equal(got, plain)  # off: the release's loss, bit for bit


def test_foreground_background_term_matches_its_formula_and_pushes_the_right_way():
    torch.manual_seed(1)
    D, tau = 4, 0.1
    rows = F.normalize(torch.randn(6, D, dtype=torch.float64), dim=-1)
    b = F.normalize(torch.randn(D, dtype=torch.float64), dim=0)
    fg = torch.randn(5, D, dtype=torch.float64, requires_grad=True)
    bg = torch.randn(3, D, dtype=torch.float64, requires_grad=True)
    fok = torch.tensor([True, True, False, True, True])
    bok = torch.tensor([True, False, True])
    got = L.foreground_background_loss(fg, fok, bg, bok, rows, b, tau)

    def m(x):
        x = x / x.norm()
        return math.log(sum(math.exp(float(x @ r) / tau) for r in rows)) - float(x @ b) / tau

    sp = lambda z: math.log1p(math.exp(z))  # noqa: E731
    want = 0.5 * sum(sp(-m(fg[i].detach())) for i in range(5) if fok[i]) / 4 \
        + 0.5 * sum(sp(m(bg[i].detach())) for i in range(3) if bok[i]) / 2
    assert abs(float(got) - want) < 1e-10  # float64
    got.backward()
    assert torch.all(fg.grad[2] == 0) and torch.all(bg.grad[1] == 0)  # invalid: no gradient
    # a step down the gradient raises the body pixels' margin and lowers the background's
    step = 1e-3
    before_f, before_b = m(fg[0].detach()), m(bg[0].detach())
    assert m((fg - step * fg.grad)[0].detach()) > before_f
    assert m((bg - step * bg.grad)[0].detach()) < before_b
    # no valid pixel on either side: 0, with a graph
    none = L.foreground_background_loss(fg, torch.zeros(5, dtype=torch.bool), bg,
                                        torch.zeros(3, dtype=torch.bool), rows, b, tau)
    assert float(none) == 0.0 and none.requires_grad


def test_options_are_off_by_default_and_checked():
    s = LossSettings()
    assert s.mirror_negative_weight == 1.0 and s.foreground_weight == 0.0
    with pytest.raises(ValueError, match="mirror_negative_weight"):
        TrainConfig(loss=LossSettings(mirror_negative_weight=0.5))
    with pytest.raises(ValueError, match="foreground_weight"):
        TrainConfig(loss=LossSettings(foreground_weight=-1.0))


def test_a_run_with_both_options_logs_the_term(tmp_path):
    cfg = tiny_config(steps=2, loss=LossSettings(mirror_negative_weight=4.0,
                                                 foreground_weight=0.5,
                                                 foreground_per_image=8,
                                                 repulsion_halo_per_image=4))
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(32, 4), show_progress=False)
    assert tr.mirror is not None and tr.mirror.any()
    tr.run()
    rec = tr.history[-1]
    assert rec["foreground"] > 0 and math.isfinite(rec["total"])
    assert rec["images"] == rec["step"] * cfg.batch_size == 4  # the record's images seen
    off = Trainer(tiny_config(steps=1), tmp_path / "off", dataset=CachedSamples(32, 4),
                  show_progress=False)
    assert off.mirror is None
    off.run()
    assert "foreground" not in off.history[-1]


def test_a_checkpoint_written_before_the_options_resumes(tmp_path):
    """A checkpoint whose configuration predates the new fields (loss options, compile,
    context stage) resumes: the missing fields read as their defaults, the old behaviour."""
    from nbf.train.checkpoint import load_checkpoint, save_checkpoint

    cfg = tiny_config(steps=2, checkpoint_every=1)
    tr = Trainer(cfg, tmp_path, dataset=CachedSamples(32, 4), show_progress=False)
    tr.run(stop_at=1)
    path = tmp_path / "last.ckpt"
    state = load_checkpoint(path)
    for k in ("mirror_negative_weight", "foreground_weight", "foreground_per_image"):
        del state["config"]["loss"][k]
    del state["config"]["compile"]
    for k in ("context_layers", "context_dim", "context_heads"):
        del state["config"]["model"][k]
    save_checkpoint(path, state)
    again = Trainer(cfg, tmp_path, resume=True, dataset=CachedSamples(32, 4),
                    show_progress=False)
    assert again.step == 1
    # a field that is given and differs is still refused
    state["config"]["loss"]["temperature"] = 0.5
    save_checkpoint(path, state)
    with pytest.raises(ValueError, match="loss.temperature"):
        Trainer(cfg, tmp_path, resume=True, dataset=CachedSamples(32, 4), show_progress=False)
