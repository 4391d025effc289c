"""The bank's re-estimation (nbf.train.bank_refit): every seen row the normalised mean of the
network's features over the images, the rest of the file as it was; bad input refused."""

import warnings

import pytest
import torch
import torch.nn.functional as F

from nbf.train import Trainer, export_pretrained
from train_fixtures import CachedSamples, tiny_config

warnings.filterwarnings("ignore", category=RuntimeWarning)


@pytest.fixture(scope="module")
def network(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("refit")
    tr = Trainer(tiny_config(steps=1), tmp / "run", dataset=CachedSamples(32, 4),
                 show_progress=False)
    tr.run()
    return export_pretrained(tmp / "run" / "last.ckpt", tmp / "net.pt", torch.float32)


def _reference_rows(path, num, seed):
    """Per-pixel accumulation with index_add in float64, no splat: the independent reference."""
    from nbf.body import load_template
    from nbf.model import load_pretrained
    from nbf.nbv import NeuralBodyVolume
    from nbf.nbv.labels import feature_labels
    from nbf.train.bank_refit import refit_images

    net, bank = load_pretrained(path)
    blob = torch.load(path, weights_only=True)
    nbv = NeuralBodyVolume.from_settings(load_template(), blob["nbv"])
    N, O, D = bank.features.shape
    sums = torch.zeros(N * O, D, dtype=torch.float64)
    counts = torch.zeros(N * O, dtype=torch.float64)
    data = refit_images(num, seed, 32)
    for i in range(num):
        s = data[i]
        with torch.no_grad():
            f = net(s["image"][None].float()).features[0].double()  # D x h x w
        lab = feature_labels(nbv, s["surface_map"][None], s["occlusion_mask"][None],
                             s["smpl_joints3d"][None, :, :3].float())
        k, o, occ = lab.kernel_map[0], lab.orientation_map[0], lab.occluded_map[0]
        keep = (k >= 0) & ~occ
        ids = (k * O + o.clamp(min=0))[keep]
        sums.index_add_(0, ids, f.permute(1, 2, 0)[keep])
        counts.index_add_(0, ids, torch.ones(len(ids), dtype=torch.float64))
    return bank.rows(), sums, counts


def test_refit_rows_are_the_feature_means(network, tmp_path):
    from nbf.model import load_pretrained
    from nbf.train.bank_refit import refit_bank

    rec = refit_bank(network, tmp_path / "refit.pt", num_images=3, seed=5, workers=0,
                     progress=False)
    old, sums, counts = _reference_rows(network, 3, 5)
    seen = counts > 0
    assert rec["rows_seen"] == int(seen.sum()) > 0 and rec["seed"] == 5
    net0, bank0 = load_pretrained(network)
    net1, bank1 = load_pretrained(tmp_path / "refit.pt")
    new = bank1.rows()
    want = F.normalize(sums[seen] / counts[seen, None], dim=1).float()
    # float32 features summed per image in float32 by splat (a few hundred pixels a row at
    # most, relative error ~1e-6) against float64 here; after normalising, 1e-5 is ample
    assert torch.allclose(new[seen], want, atol=1e-5)
    assert not torch.allclose(new[seen], old[seen], atol=1e-3)  # it did move them
    assert torch.equal(new[~seen], old[~seen])  # unseen rows keep their trained value
    assert torch.equal(bank1.background, bank0.background)
    for k, v in net0.state_dict().items():
        assert torch.equal(v, net1.state_dict()[k])
    blob = torch.load(tmp_path / "refit.pt", weights_only=True)
    assert blob["bank_refit"]["num_images"] == 3 and blob["bank"]["features"].dtype == torch.float32


def test_refit_default_seed_is_not_the_training_seed(network, tmp_path):
    from nbf.train.bank_refit import REFIT_SEED_OFFSET, refit_bank

    rec = refit_bank(network, tmp_path / "r.pt", num_images=1, workers=0, progress=False)
    train_seed = torch.load(network, weights_only=True)["train_config"]["data"]["seed"]
    assert rec["seed"] == train_seed + REFIT_SEED_OFFSET != train_seed


def test_refit_refuses_bad_input(network, tmp_path):
    from nbf.errors import InputError, OutputError
    from nbf.train.bank_refit import refit_bank

    with pytest.raises(InputError, match="num_images must be a positive integer"):
        refit_bank(network, tmp_path / "r.pt", num_images=0)
    with pytest.raises(OutputError, match="is a folder"):
        refit_bank(network, tmp_path, num_images=1)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(InputError, match="not an nbf network file"):
        refit_bank(other, tmp_path / "r.pt", num_images=1)
    (tmp_path / "text.pt").write_text("not a torch file")
    with pytest.raises(InputError, match="not an nbf network file"):
        refit_bank(tmp_path / "text.pt", tmp_path / "r.pt", num_images=1)
    with pytest.raises(FileNotFoundError, match="no network file"):
        refit_bank(tmp_path / "missing.pt", tmp_path / "r.pt", num_images=1)
    assert not (tmp_path / "r.pt").exists()


def test_export_refit_flag(network, tmp_path, capsys):
    from nbf.cli import main

    ckpt = network.parent / "run" / "last.ckpt"
    assert main(["export", str(ckpt), str(tmp_path / "n.pt"), "--refit-bank", "0"]) == 2
    assert "--refit-bank must be a positive number" in capsys.readouterr().err
    assert not (tmp_path / "n.pt").exists()
    assert main(["export", str(ckpt), str(tmp_path / "n.pt"), "--refit-bank", "2",
                 "--device", "tpu"]) == 2  # refused before the export is written
    assert "--device" in capsys.readouterr().err and not (tmp_path / "n.pt").exists()
    assert main(["export", str(ckpt), str(tmp_path / "n.pt"), "--refit-bank", "2",
                 "--device", "cpu", "--workers", "0"]) == 0
    assert "bank re-estimated over 2 training images" in capsys.readouterr().out
    assert torch.load(tmp_path / "n.pt", weights_only=True)["bank_refit"]["num_images"] == 2
    # a network file in place of the checkpoint: its bank re-estimated, nothing else changed
    assert main(["export", str(network), str(tmp_path / "m.pt"), "--refit-bank", "2",
                 "--device", "cpu", "--workers", "0"]) == 0
    a, b = (torch.load(p, weights_only=True) for p in (network, tmp_path / "m.pt"))
    assert b["bank_refit"]["num_images"] == 2 and not torch.equal(a["bank"]["features"],
                                                                  b["bank"]["features"])
    assert all(torch.equal(v, b["net"][k]) for k, v in a["net"].items())
    # without --refit-bank a network file is still refused, with what to do
    assert main(["export", str(network), str(tmp_path / "k.pt")]) == 2
    assert "not an nbf training checkpoint" in capsys.readouterr().err
