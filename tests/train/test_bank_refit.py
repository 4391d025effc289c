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
    assert "bank re-estimated (mean) over 2 training images" in capsys.readouterr().out
    assert torch.load(tmp_path / "n.pt", weights_only=True)["bank_refit"]["num_images"] == 2
    # a network file in place of the checkpoint: its bank re-estimated, nothing else changed
    assert main(["export", str(network), str(tmp_path / "m.pt"), "--refit-bank", "2",
                 "--device", "cpu", "--workers", "0"]) == 0
    a, b = (torch.load(p, weights_only=True) for p in (network, tmp_path / "m.pt"))
    assert b["bank_refit"]["num_images"] == 2 and not torch.equal(a["bank"]["features"],
                                                                  b["bank"]["features"])
    assert all(torch.equal(v, b["net"][k]) for k, v in a["net"].items())
    assert main(["export", str(network), str(tmp_path / "s.pt"), "--refit-bank", "8",
                 "--refit-method", "softmax", "--refit-steps", "3", "--device", "cpu",
                 "--workers", "0"]) == 0
    assert "held-out top-1: trained rows" in capsys.readouterr().out
    assert torch.load(tmp_path / "s.pt", weights_only=True)["bank_refit"]["softmax"]["steps"] == 3
    assert main(["export", str(ckpt), str(tmp_path / "t.pt"), "--refit-method",
                 "softmax"]) == 2
    assert "--refit-method needs --refit-bank N" in capsys.readouterr().err
    assert main(["export", str(network), str(tmp_path / "t.pt"), "--refit-bank", "8",
                 "--refit-method", "softmax", "--refit-steps", "0"]) == 2
    assert "--refit-steps must be a positive integer" in capsys.readouterr().err
    assert not (tmp_path / "t.pt").exists()
    # without --refit-bank a network file is still refused, with what to do
    assert main(["export", str(network), str(tmp_path / "k.pt")]) == 2
    assert "not an nbf training checkpoint" in capsys.readouterr().err


def test_softmax_fit_moves_the_boundaries_mean_rows_get_wrong():
    # Three rows in 2D with pixels spread uniformly in angle: class 0 over [0°, 60°), class 1
    # over [60°, 70°), class 2 over [70°, 180°). The mean rows (30°, 65°, 125°) split at the
    # bisectors 47.5° and 95°, so 37.5° of the 180° go to the wrong row (top-1 79 %); rows at
    # 55°, 65° and 75° would get every pixel right. The fit must gain most of that.
    from nbf.train.bank_refit import _fit_rows, _top1

    def draw(n, seed):
        g = torch.Generator().manual_seed(seed)
        a = torch.rand(n, generator=g) * torch.pi
        ids = (a >= torch.pi / 3).long() + (a >= 7 * torch.pi / 18).long()
        return torch.stack([a.cos(), a.sin()], 1), ids

    f, ids = draw(20000, 0)
    fh, ih = draw(5000, 1)
    sums = torch.zeros(3, 2).index_add_(0, ids, f)
    mean = F.normalize(sums, dim=1)
    seen = torch.ones(3, dtype=torch.bool)
    rows, rec = _fit_rows(mean, mean.clone(), seen, f.half(), ids, fh.half(), ih, steps=300,
                          lr=0.01, temperature=0.07, batch_pixels=4096, check_every=25,
                          seed=0, progress=False)
    m, k = _top1(fh, ih, mean), _top1(fh, ih, rows)
    assert abs(m - (1 - 37.5 / 180)) < 0.02  # the analytic share of the mean rows
    assert k > m + 0.10, (m, k)
    assert rec["softmax"]["held_top1"]["kept"] == pytest.approx(k, abs=1e-4)
    assert torch.allclose(rows.norm(dim=1), torch.ones(3), atol=1e-6)


def test_softmax_refit_keeps_the_best_held_out_rows(network, tmp_path):
    from nbf.model import load_pretrained
    from nbf.train.bank_refit import _top1, refit_bank, refit_images

    rec = refit_bank(network, tmp_path / "soft.pt", num_images=8, seed=5, workers=0,
                     progress=False, method="softmax", steps=20, lr=0.01, held_share=0.25,
                     check_every=5, batch_pixels=512)
    s = rec["softmax"]
    assert rec["method"] == "softmax" and s["kept_step"] in (0, 5, 10, 15, 20)
    assert len(s["checks"]) == 4 and s["held_top1"]["kept"] >= s["held_top1"]["mean"]
    # the mean rows of the first six images, and the held-out share of the kept rows on the
    # last two, recomputed here image by image
    old, sums, counts = _reference_rows(network, 6, 5)
    seen = counts > 0
    mean = torch.where(seen[:, None], F.normalize(sums / counts.clamp(min=1)[:, None],
                                                  dim=1).float(), old)
    from nbf.body import load_template
    from nbf.model.bank import label_ids
    from nbf.nbv import NeuralBodyVolume
    from nbf.nbv.labels import feature_labels

    net, bank = load_pretrained(network)
    blob = torch.load(network, weights_only=True)
    nbv = NeuralBodyVolume.from_settings(load_template(), blob["nbv"])
    data = refit_images(8, 5, 32)
    fs, ts = [], []
    for i in (6, 7):
        x = data[i]
        with torch.no_grad():
            f = net(x["image"][None].float()).features.float()
        lab = feature_labels(nbv, x["surface_map"][None], x["occlusion_mask"][None],
                             x["smpl_joints3d"][None, :, :3].float())
        ids = label_ids(lab.kernel_map, lab.orientation_map, lab.occluded_map,
                        bank.features.shape[1])
        fs.append(f.permute(0, 2, 3, 1)[ids >= 0])
        ts.append(ids[ids >= 0])
    fh, th = torch.cat(fs), torch.cat(ts)
    assert s["held_pixels"] == fh.shape[0] > 0
    # the refit scores half-precision features of batched forwards: a pixel within ~1e-3 of a
    # tie may flip, so allow two pixels' share
    tol = 2 / fh.shape[0]
    assert s["held_top1"]["mean"] == pytest.approx(_top1(fh, th, mean), abs=tol)
    kept = load_pretrained(tmp_path / "soft.pt")[1].rows()
    assert s["held_top1"]["kept"] == pytest.approx(_top1(fh, th, kept), abs=tol)
    assert torch.allclose(kept.norm(dim=1), torch.ones(len(kept)), atol=1e-5)
    assert torch.equal(kept[~seen], old[~seen])
    if s["kept_step"] == 0:  # nothing beat the mean rows: they are what was written
        assert torch.allclose(kept, mean, atol=1e-5)


def test_softmax_refit_refuses_bad_settings(network, tmp_path):
    from nbf.errors import InputError
    from nbf.train.bank_refit import refit_bank

    with pytest.raises(InputError, match="method must be one of"):
        refit_bank(network, tmp_path / "r.pt", num_images=4, method="median")
    with pytest.raises(InputError, match="needs some on both sides"):
        refit_bank(network, tmp_path / "r.pt", num_images=2, method="softmax")
    with pytest.raises(InputError, match="steps must be a positive integer"):
        refit_bank(network, tmp_path / "r.pt", num_images=16, method="softmax", steps=0)
    assert not (tmp_path / "r.pt").exists()
