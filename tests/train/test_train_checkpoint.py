"""Checkpoints: corrupt files refused, atomic writes, and an exact resume."""

import dataclasses
import json
import warnings

import pytest
import torch

from nbf.train import CheckpointError, Trainer, load_checkpoint, save_checkpoint
from train_fixtures import CachedSamples, tiny_config

warnings.filterwarnings("ignore", category=RuntimeWarning)


def test_corrupt_checkpoint_refused(tmp_path):
    p = save_checkpoint(tmp_path / "a.ckpt", {"step": 3, "w": torch.arange(1000.0)})
    assert load_checkpoint(p)["step"] == 3
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01  # one flipped bit in the tensor data
    (tmp_path / "b.ckpt").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupt or truncated: its checksum does not match"):
        load_checkpoint(tmp_path / "b.ckpt")
    (tmp_path / "c.ckpt").write_bytes(p.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="checksum"):
        load_checkpoint(tmp_path / "c.ckpt")
    torch.save({"step": 1}, tmp_path / "d.ckpt")
    with pytest.raises(CheckpointError, match="not an nbf training checkpoint"):
        load_checkpoint(tmp_path / "d.ckpt")


def test_interrupted_write_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    p = save_checkpoint(tmp_path / "last.ckpt", {"step": 1})

    def killed(*a, **k):
        raise KeyboardInterrupt  # a kill between writing the temporary file and the rename

    monkeypatch.setattr("nbf.train.checkpoint.os.replace", killed)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(p, {"step": 2})
    assert load_checkpoint(p)["step"] == 1
    assert sorted(x.name for x in tmp_path.iterdir()) == ["last.ckpt"]  # no temporary left


def _state(tr: Trainer):
    return {**{"m." + k: v for k, v in tr.net.state_dict().items()},
            **{"b." + k: v for k, v in tr.bank.state_dict().items()}}


def test_resume_equals_uninterrupted_run(tmp_path):
    torch.use_deterministic_algorithms(True)
    data = CachedSamples(32, 8)
    cfg = tiny_config(steps=2, checkpoint_every=1)
    full = Trainer(cfg, tmp_path / "full", dataset=data, show_progress=False)
    full.run()
    part = Trainer(cfg, tmp_path / "part", dataset=data, show_progress=False)
    part.run(stop_at=1)  # the "interruption": the process ends after the step-1 checkpoint
    del part
    # ... and, killed later, had logged a step past that checkpoint, which the resumed run redoes
    log_file = tmp_path / "part" / "log.jsonl"
    last = json.loads(log_file.read_text().splitlines()[-1])
    with open(log_file, "a") as f:
        f.write(json.dumps({**last, "step": 2, "total": -1.0}) + "\n")
    resumed = Trainer(cfg, tmp_path / "part", resume=True, dataset=data, show_progress=False)
    assert resumed.step == 1
    resumed.run()
    a, b = _state(full), _state(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k  # bitwise on the CPU
    sa, sb = full.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert all(torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]) for i in sa)
    log = (tmp_path / "part" / "log.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in log] == [1, 2]
    assert json.loads(log[-1])["total"] != -1.0  # the redone step's own line, not the stale one
    assert (tmp_path / "part" / "loss_curve.png").stat().st_size > 0

    other = tiny_config(steps=2, seed=1)
    with pytest.raises(CheckpointError, match="another configuration: seed: 0 → 1"):
        Trainer(other, tmp_path / "part", resume=True, dataset=data, show_progress=False)


def test_export_and_load_pretrained(tmp_path):
    from nbf.model import load_pretrained
    from nbf.train import export_pretrained

    data = CachedSamples(32, 8)
    tr = Trainer(tiny_config(steps=1), tmp_path / "run", dataset=data, show_progress=False)
    tr.run()
    f = export_pretrained(tmp_path / "run" / "last.ckpt", tmp_path / "net.pt", torch.float32)
    net, bank = load_pretrained(f)
    assert torch.equal(bank.features, tr.bank.features)
    x = data[0]["image"][None]
    with torch.no_grad():
        assert torch.equal(net(x).features, tr.net.eval()(x).features)
    blob = torch.load(f, weights_only=True)
    assert blob["train_config"]["steps"] == 1 and blob["train_config"]["data"]["crop_size"] == 32
    with pytest.raises(FileNotFoundError, match="no pretrained network"):
        load_pretrained(tmp_path / "missing.pt")


def test_init_starts_from_a_pretrained_file(tmp_path):
    from nbf.model.net import PRETRAINED_PATH
    from nbf.train import export_pretrained

    data = CachedSamples(32, 8)
    first = Trainer(tiny_config(steps=2), tmp_path / "a", dataset=data, show_progress=False)
    first.run()
    f = export_pretrained(tmp_path / "a" / "last.ckpt", tmp_path / "net.pt", torch.float32)
    # another seed: without init its initial weights and bank would differ from the file's;
    # the data seed is the file's, so the run would re-read its samples: said once
    with pytest.warns(RuntimeWarning, match="trained on data seed 0 .* set data.seed"):
        tuned = Trainer(tiny_config(steps=2, seed=3, init=str(f)), tmp_path / "b",
                        dataset=data, show_progress=False)
    fresh = tiny_config(steps=2, init=str(f))
    fresh = dataclasses.replace(fresh, data=dataclasses.replace(fresh.data, seed=5))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*data seed")  # a new seed: nothing to say
        Trainer(fresh, tmp_path / "f", dataset=data, show_progress=False)
    assert torch.equal(tuned.bank.features, first.bank.features)
    for k, v in first.net.state_dict().items():
        assert torch.equal(tuned.net.state_dict()[k], v), k
    assert tuned.step == 0 and tuned.optimizer.state_dict()["state"] == {}  # a fresh optimiser
    tuned.run()
    assert tuned.step == 2
    # resuming a fine-tune reads its checkpoint, whether or not init is given again
    more = Trainer(tiny_config(steps=3, seed=3), tmp_path / "b", resume=True, dataset=data,
                   show_progress=False)
    assert more.step == 2 and torch.equal(more.bank.features, tuned.bank.features)

    # a file written before a NetConfig field existed reads as that field's default
    blob = torch.load(f, weights_only=True)
    del blob["net_config"]["head_grid"]
    torch.save(blob, tmp_path / "old.pt")
    Trainer(tiny_config(steps=2, init=str(tmp_path / "old.pt")), tmp_path / "g", dataset=data,
            show_progress=False)
    grid = tiny_config(steps=2, init=str(tmp_path / "old.pt"))
    grid = dataclasses.replace(grid, model=dataclasses.replace(grid.model, head_grid=2))
    with pytest.raises(CheckpointError, match=r"model.head_grid: 1 \(file\) vs 2"):
        Trainer(grid, tmp_path / "h", dataset=data, show_progress=False)

    # another orientation scheme with as many bins: the network from the file, each kernel's
    # rows at the mean of its old rows (normalised)
    rebin = tiny_config(steps=2, init=str(f))
    rebin = dataclasses.replace(rebin, nbv=dataclasses.replace(rebin.nbv,
                                                               orientation_scheme="paper"))
    moved = Trainer(rebin, tmp_path / "r", dataset=data, show_progress=False)
    for k, v in first.net.state_dict().items():
        assert torch.equal(moved.net.state_dict()[k], v), k
    mean = torch.nn.functional.normalize(first.bank.features.mean(1), dim=-1)
    # float32 mean and normalisation of the same numbers: a few ulps
    assert torch.allclose(moved.bank.features, mean[:, None].expand_as(moved.bank.features),
                          atol=1e-6)
    assert torch.equal(moved.bank.background, first.bank.background)

    wide = tiny_config(steps=2, init=str(f))
    wide = dataclasses.replace(wide, model=dataclasses.replace(wide.model, feature_dim=16))
    with pytest.raises(CheckpointError, match=r"model.feature_dim: 8 \(file\) vs 16"):
        Trainer(wide, tmp_path / "c", dataset=data, show_progress=False)
    with pytest.raises(FileNotFoundError, match="init: no pretrained network file"):
        Trainer(tiny_config(init=str(tmp_path / "none.pt")), tmp_path / "d", dataset=data,
                show_progress=False)
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="is not readable"):
        Trainer(tiny_config(init=str(tmp_path / "junk.pt")), tmp_path / "e", dataset=data,
                show_progress=False)
    # "shipped" names the package's network, whose architecture the tiny config is not
    if PRETRAINED_PATH.is_file():
        with pytest.raises(CheckpointError, match="another architecture"):
            Trainer(tiny_config(init="shipped"), tmp_path / "f", dataset=data,
                    show_progress=False)
    with pytest.raises(ValueError, match="exclusive"):
        cfg = tiny_config(init=str(f))
        dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, backbone_weights="w.pt"))


def test_a_sampling_state_of_another_generator_reseeds(tmp_path):
    """A checkpoint whose background-sampling state came from a generator of another device
    (the sampler now draws on the training device) resumes with a new stream seeded from the
    run's seed, rank and step, not an error."""
    data = CachedSamples(32, 8)
    cfg = tiny_config(steps=2, checkpoint_every=1)
    tr = Trainer(cfg, tmp_path, dataset=data, show_progress=False)
    tr.run(stop_at=1)
    state = load_checkpoint(tmp_path / "last.ckpt")
    state["rng"][0]["sample"] = torch.zeros(16, dtype=torch.uint8)  # not a CPU generator's state
    save_checkpoint(tmp_path / "last.ckpt", state)
    with pytest.warns(RuntimeWarning, match="another device's; sampling resumes at step 1"):
        resumed = Trainer(cfg, tmp_path, resume=True, dataset=data, show_progress=False)
    from nbf.train.trainer import RESEED_STRIDE

    want = torch.Generator().manual_seed(cfg.seed * 7919 + 1 + 0 + RESEED_STRIDE * 1)
    assert torch.equal(torch.rand(5, generator=resumed.sample_gen), torch.rand(5, generator=want))
    assert resumed.run() == 2
