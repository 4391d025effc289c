"""Every door of the command line answers a bad input with one line and exit code 2.

Each case runs the real ``nbf`` argument parser and handler (``nbf.cli.main`` in this process,
stderr captured; a few through ``python -m nbf`` in a subprocess) and asserts: exit code 2,
exactly one line on stderr of the form ``nbf <command>: <message>``, no traceback, and no
output written (the output folder absent, or an existing file untouched). The cases are the
ones issue 45 found, plus the inputs that would reach the renderer and the network with a bad
shape, device or size. Most fail before any heavy work, which keeps the module fast.

The second half checks what "nothing lost" means: an interrupted ``nbf train`` saves and
says how to resume, ``--resume`` alone continues, ``nbf export`` writes the file
``--checkpoint`` takes, and ``nbf fit`` keeps every input's result.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import re
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import nbf
from nbf.cli import main
from nbf.model import FeatureBank, NBFNet, NetConfig
from nbf.model.net import PRETRAINED_FORMAT
from nbf.train.checkpoint import output_mode, save_checkpoint

pytestmark = pytest.mark.usefixtures("one_thread")

REPO = Path(__file__).resolve().parents[2]
TINY_NBV = {"num_kernels": 100, "orientation_scheme": "paper", "num_orientations": 4,
            "precision": "spacing"}
TINY_TRAIN_TOML = """steps = 4
batch_size = 2
log_every = 1
checkpoint_every = 100
amp = false
device = "cpu"
[model]
feature_dim = 8
encoder_stages = 3
decoder_channels = [16, 16]
head_hidden = 32
[nbv]
num_kernels = 100
[data]
crop_size = 32
workers = 0
[optim]
lr = 1e-3
warmup_steps = 1
"""


def run_cli(argv, cwd: Path):
    """(exit code, stdout, stderr) of ``nbf ARGV`` run in this process from ``cwd``."""
    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
                warnings.catch_warnings():
            # this environment's torchvision does not import; the network says so once
            warnings.filterwarnings("ignore", message=".*torchvision does not import")
            try:
                code = main([str(a) for a in argv])
            except SystemExit as e:  # argparse's usage errors
                code = e.code
    finally:
        os.chdir(old)
    return code, out.getvalue(), err.getvalue()


def assert_one_line_error(code, err: str, command: str, pattern: str):
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1 and err.endswith("\n"), err
    assert lines[0].startswith(f"nbf {command}: "), err
    assert re.search(pattern, lines[0][len(f"nbf {command}: "):]), lines[0]


# ---------------------------------------------------------------------------- the inputs

def _tiny_network(path: Path) -> Path:
    """A random network in export_pretrained's layout."""
    torch.manual_seed(0)
    cfg = NetConfig(feature_dim=8, encoder_stages=3, decoder_channels=(16, 16), head_hidden=32)
    net, bank = NBFNet(cfg), FeatureBank(TINY_NBV["num_kernels"], 4, 8, queue_size=16)
    cast = lambda sd: {k: v.to(torch.bfloat16) if v.is_floating_point() else v  # noqa: E731
                       for k, v in sd.items()}
    torch.save({"format": PRETRAINED_FORMAT, "net_config": dataclasses.asdict(cfg),
                "net": cast(net.state_dict()), "bank": cast(bank.state_dict()), "step": 7,
                "nbv": TINY_NBV}, path)
    return path


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """A folder of the files the cases name (relative paths: the cases run in it)."""
    d = tmp_path_factory.mktemp("doors")
    configs = {"garbled.toml": "steps = = 3\n", "garbled.json": '{"steps": 3,',
               "unknown.toml": "stepz = 3\n", "wrongtype.toml": 'steps = "3"\n',
               "zero.toml": "steps = 0\n", "depth.toml": "[model]\nbackbone_depth = 20\n",
               "config.yaml": "steps: 3\n", "crop.toml": "[data]\ncrop_size = 100\n"}
    for name, text in configs.items():
        (d / name).write_text(text)
    (d / "afile").write_text("an existing file\n")
    rng = np.random.default_rng(0)
    cv2.imwrite(str(d / "person.jpg"), rng.integers(0, 255, (120, 90, 3), dtype=np.uint8))
    cv2.imwrite(str(d / "dot.png"), np.zeros((1, 1, 3), np.uint8))
    (d / "outside.json").write_text(json.dumps({"person.jpg": [200, 10, 260, 100]}))
    _tiny_network(d / "net.pt")
    (d / "corrupt.pt").write_bytes((d / "net.pt").read_bytes()[:3000])
    save_checkpoint(d / "train.ckpt", {"step": 1})  # a training checkpoint (its header counts)
    return d


BAD = [  # (argv, command, what the line must say); OUT is the output the case must not write
    # nbf eval: silently other values, tracebacks, and an --out found only after the work
    (["eval", "--num", "0", "--out", "OUT"], "eval", r"^--num must be >= 1, got 0"),
    (["eval", "--num", "-1", "--out", "OUT"], "eval", r"^--num must be >= 1, got -1"),
    (["eval", "--data", "synth:nosuch", "--out", "OUT"], "eval", r"--data synth:nosuch.*synth:test"),
    (["eval", "--data", "missing.npz", "--out", "OUT"], "eval", r"--data missing.npz"),
    (["eval", "--out", "afile"], "eval", r"--out afile is an existing file"),
    (["eval", "--checkpoint", "train.ckpt", "--out", "OUT"], "eval",
     r"--checkpoint train.ckpt is a training checkpoint.*nbf export"),
    (["eval", "--checkpoint", "corrupt.pt", "--num", "1", "--out", "OUT"], "eval",
     r"--checkpoint corrupt.pt is not a usable nbf network file"),
    (["eval", "--checkpoint", "a=net.pt", "--checkpoint", "a=net.pt", "--out", "OUT"], "eval",
     r"--checkpoint names must differ"),
    (["eval", "--textures", "nosuchdir", "--out", "OUT"], "eval", r"--textures nosuchdir"),
    # what would reach the network / renderer with a bad size, count or device
    (["eval", "--crop-size", "100", "--out", "OUT"], "eval", r"--crop-size must be a positive multiple of 32"),
    (["eval", "--batch-size", "0", "--out", "OUT"], "eval", r"--batch-size must be >= 1"),
    (["eval", "--search-chunk", "0", "--out", "OUT"], "eval", r"--search-chunk must be >= 1"),
    (["eval", "--fit-steps", "40,x", "--out", "OUT"], "eval", r"--fit-steps must be 2 comma"),
    (["eval", "--device", "tpu", "--out", "OUT"], "eval", r"^--device must be cpu, cuda or cuda:N"),
    (["eval", "--fit-option", "lr=-1", "--num", "1", "--out", "OUT"], "eval",
     r"--fit-option: lr must be > 0"),
    (["eval", "--fit-option", "temperature=0", "--num", "1", "--out", "OUT"], "eval",
     r"--fit-option: temperature must be > 0"),
    # nbf demo: IndexError at 0, 4 silently at 9
    (["demo", "--num", "0", "--out", "OUT"], "demo", r"--num must be 1 to 4"),
    (["demo", "--num", "9", "--out", "OUT"], "demo", r"--num must be 1 to 4"),
    (["demo", "--out", "afile"], "demo", r"--out afile is an existing file"),
    (["demo", "--checkpoint", "train.ckpt", "--out", "OUT"], "demo", r"is a training checkpoint"),
    (["demo", "--device", "tpu", "--out", "OUT"], "demo", r"^--device must be"),
    (["demo", "--steps-scale", "0", "--out", "OUT"], "demo", r"^--steps-scale must be > 0"),
    # nbf train: every bad config inside a traceback; crop_size 100 wrote config.json, then died
    (["train", "--config", "garbled.toml", "--out", "OUT"], "train", r"garbled.toml does not parse"),
    (["train", "--config", "garbled.json", "--out", "OUT"], "train", r"garbled.json does not parse"),
    (["train", "--config", "unknown.toml", "--out", "OUT"], "train", r"unknown config key.*stepz"),
    (["train", "--config", "wrongtype.toml", "--out", "OUT"], "train", r"steps must be int"),
    (["train", "--config", "zero.toml", "--out", "OUT"], "train", r"steps must be >= 1, got 0"),
    (["train", "--config", "depth.toml", "--out", "OUT"], "train", r"model.backbone_depth must be one of \[18, 34, 50\], got 20"),
    (["train", "--config", "config.yaml", "--out", "OUT"], "train", r"use a .json or .toml file"),
    (["train", "--config", "crop.toml", "--out", "OUT"], "train", r"data.crop_size must be a positive multiple of 32 .*got 100"),
    (["train", "--config", "nosuch.toml", "--out", "OUT"], "train", r"nosuch.toml does not exist"),
    (["train", "--out", "afile"], "train", r"--out afile is an existing file"),
    (["train", "--out", "OUT", "--resume"], "train", r"--resume: .*last.ckpt does not exist"),
    (["train", "--out", "OUT", "--init", "train.ckpt"], "train", r"--init train.ckpt is a training checkpoint"),
    (["train", "--out", "OUT", "--stop-after", "0"], "train", r"--stop-after must be > 0"),
    # nbf fit: torch's weights_only advice for a training checkpoint; bad images and boxes
    (["fit", "person.jpg", "--checkpoint", "train.ckpt", "--out", "OUT"], "fit",
     r"--checkpoint train.ckpt is a training checkpoint, not a network file: export .*nbf export"),
    (["fit", "person.jpg", "--checkpoint", "nosuch.pt", "--out", "OUT"], "fit", r"--checkpoint nosuch.pt does not exist"),
    (["fit", "person.jpg", "--checkpoint", "corrupt.pt", "--out", "OUT"], "fit", r"not a usable nbf network file"),
    (["fit", "dot.png", "--checkpoint", "net.pt", "--out", "OUT"], "fit", r"1 x 1 px, smaller than the 32 px"),
    (["fit", "nosuch.jpg", "--out", "OUT"], "fit", r"image nosuch.jpg does not exist"),
    (["fit", "afile", "--out", "OUT"], "fit", r"image afile cannot be read"),
    (["fit", "person.jpg", "--boxes", "outside.json", "--checkpoint", "net.pt", "--out", "OUT"],
     "fit", r"lies outside the image \(90 x 120 px\)"),
    (["fit", "person.jpg", "--out", "afile"], "fit", r"--out afile is an existing file"),
    (["fit", "person.jpg", "--checkpoint", "net.pt", "--device", "tpu", "--out", "OUT"], "fit", r"^--device must be"),
    (["fit", "person.jpg", "--checkpoint", "net.pt", "--batch-size", "0", "--out", "OUT"], "fit", r"^--batch-size must be >= 1"),
    (["fit", "person.jpg", "--checkpoint", "net.pt", "--steps-scale", "0", "--out", "OUT"], "fit", r"^--steps-scale must be > 0"),
    (["fit", "person.jpg", "--checkpoint", "net.pt", "--focal", "-1", "--out", "OUT"], "fit", r"^--focal must be > 0"),
    (["fit", "person.jpg", "--fit-option", "stages=3", "--out", "OUT"], "fit", r"--fit-option.*anchor_pose_weight"),
    (["fit", "person.jpg", "--fit-schedule", "vposer", "--out", "OUT"], "fit", r"--fit-schedule: invalid choice"),
    (["fit", "person.jpg", "--checkpoint", "net.pt", "--out", "OUT", "--gmm", "nosuch.pkl"], "fit", r"^--gmm nosuch.pkl"),
    # nbf export: a network file is not what it takes; nor a folder as its output
    (["export", "net.pt", "OUT.pt"], "export", r"net.pt is not an nbf training checkpoint but a torch file"),
    (["export", "nosuch.ckpt", "OUT.pt"], "export", r"nosuch.ckpt does not exist"),
    (["export", "train.ckpt", "."], "export", r"out . is a folder"),
    # nbf data
    (["data", "synth", "--out", "OUT", "--num", "0"], "data synth", r"--num must be >= 1"),
    (["data", "synth", "--out", "afile", "--num", "2"], "data synth", r"--out afile is an existing file"),
    (["data", "preview", "missing.npz", "--out", "OUT.png"], "data preview", r"missing.npz"),
]


@pytest.mark.parametrize("argv, command, pattern", BAD, ids=[" ".join(c[0]) for c in BAD])
def test_a_bad_input_is_one_line_and_exit_2(argv, command, pattern, work):
    before = {p.name: p.read_bytes() for p in work.iterdir() if p.is_file()}
    code, out, err = run_cli(argv, work)
    assert_one_line_error(code, err, command, pattern)
    assert not (work / "OUT").exists() and not (work / "OUT.pt").exists() \
        and not (work / "OUT.png").exists()
    after = {p.name: p.read_bytes() for p in work.iterdir() if p.is_file()}
    assert after == before  # nothing written, nothing changed


def _subprocess(args, cwd):
    import nbf_ext

    # the packages this process imported (installed, or a source tree with its build), so
    # that the command line runs the same code and the same compiled kernels
    here = [str(Path(m.__file__).resolve().parents[1]) for m in (nbf, nbf_ext)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        here + [os.environ.get("PYTHONPATH", "")]), PYTHONWARNINGS="ignore::RuntimeWarning")
    return subprocess.run([sys.executable, "-m", "nbf", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("argv, command, pattern", [
    (["eval", "--num", "0", "--out", "OUT"], "eval", r"--num must be >= 1"),
    (["fit", "person.jpg", "--checkpoint", "train.ckpt", "--out", "OUT"], "fit", r"nbf export"),
    (["fit", "person.jpg"], "fit", r"required: --out"),
])
def test_the_real_command_line_says_the_same(argv, command, pattern, work):
    res = _subprocess(argv, work)
    assert_one_line_error(res.returncode, res.stderr, command, pattern)
    assert res.stdout == "" and not (work / "OUT").exists()


def test_version_names_the_package_and_the_renderer_build(work):
    import nbf_ext

    res = _subprocess(["--version"], work)
    assert res.returncode == 0, res.stderr
    line = res.stdout.strip()
    assert line.startswith(f"nbf {nbf.__version__}; renderer: ")
    want = "CPU and CUDA kernels" if nbf_ext.has_cuda_kernels() else "CPU kernels (built without"
    assert want in line


def test_the_training_magic_is_known_to_the_checks():
    from nbf.errors import _TRAINING_MAGIC
    from nbf.train.checkpoint import MAGIC

    assert _TRAINING_MAGIC == MAGIC


# ---------------------------------------------------------------------------- nothing lost

def test_interrupted_training_saves_says_how_to_resume_and_resumes(work, tmp_path,
                                                                   monkeypatch):
    from nbf.train import trainer as trainer_mod

    (tmp_path / "tiny.toml").write_text(TINY_TRAIN_TOML)
    out = tmp_path / "run"
    out.mkdir()
    stale = out / "last.ckpt.k2j4x9.tmp"  # what a save killed mid-write leaves
    stale.write_bytes(b"half a checkpoint")
    real = trainer_mod.Trainer.losses
    calls = []

    def losses(self, batch):
        calls.append(self.step)
        if len(calls) == 2:  # Ctrl-C during the second step
            os.kill(os.getpid(), signal.SIGINT)
        return real(self, batch)

    monkeypatch.setattr(trainer_mod.Trainer, "losses", losses)
    code, stdout, err = run_cli(["train", "--config", tmp_path / "tiny.toml", "--out", out,
                                 "--quiet"], tmp_path)
    assert code == 130, err
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0] == (f"nbf train: SIGINT: stopped at step 2 of 4, saved {out / 'last.ckpt'}; "
                        f"continue with: nbf train --out {out} --resume")
    assert not stale.exists()  # removed when the trainer started
    ckpt = out / "last.ckpt"
    assert (ckpt.stat().st_mode & 0o777) == output_mode() == \
        ((out / "config.json").stat().st_mode & 0o777)  # one mode for every output
    from nbf.train.checkpoint import load_checkpoint
    assert load_checkpoint(ckpt)["step"] == 2  # the step the signal interrupted, finished

    # --resume alone reads OUT/config.json and trains on to the configured 4 steps
    monkeypatch.setattr(trainer_mod.Trainer, "losses", real)
    code, stdout, err = run_cli(["train", "--out", out, "--resume", "--quiet"], tmp_path)
    assert code == 0, err
    assert "trained to step 4 of 4" in stdout
    assert load_checkpoint(ckpt)["step"] == 4

    # the training checkpoint, exported, is the network file nbf fit takes
    code, stdout, err = run_cli(["export", ckpt, tmp_path / "net.pt"], tmp_path)
    assert code == 0, err
    blob = torch.load(tmp_path / "net.pt", weights_only=True)
    assert blob["format"] == PRETRAINED_FORMAT and blob["step"] == 4
    code, stdout, err = run_cli(["fit", work / "person.jpg", "--checkpoint", tmp_path / "net.pt",
                                 "--out", tmp_path / "fitted", "--steps-scale", "0.02",
                                 "--quiet"], tmp_path)
    assert code == 0, err
    assert (tmp_path / "fitted" / "person.json").is_file()


def test_a_signal_asks_to_stop_and_a_second_one_quits():
    from nbf.train.checkpoint import StopOnSignal

    before = signal.getsignal(signal.SIGTERM)
    with StopOnSignal() as stop:
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)  # what torchrun and schedulers send
        assert stop.signal == "SIGTERM"  # the handler runs before the next bytecode
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) is before  # restored on exit


def test_fit_keeps_every_result_and_skips_tiny_images(work, tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    rng = np.random.default_rng(1)
    cv2.imwrite(str(folder / "person.jpg"), rng.integers(0, 255, (120, 90, 3), dtype=np.uint8))
    cv2.imwrite(str(folder / "person.png"), rng.integers(0, 255, (80, 160, 3), dtype=np.uint8))
    cv2.imwrite(str(folder / "dot.png"), np.zeros((1, 1, 3), np.uint8))
    # a box partly outside the image (x1 = 200 > 160): padded as the crop is, not refused
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({"person.png": [100, 10, 200, 70]}))
    code, stdout, err = run_cli(["fit", folder, "--checkpoint", work / "net.pt", "--out",
                                 tmp_path / "o", "--boxes", boxes, "--steps-scale", "0.02",
                                 "--quiet"], tmp_path)
    assert code == 1, err  # one image skipped
    assert "dot.png is 1 x 1 px, smaller than the 32 px" in err
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "person.jpg.json", "person.jpg.png", "person.png.json", "person.png.png"]
    assert "fitted 2 image(s)" in stdout and "skipped 1" in stdout
    rec = json.loads((tmp_path / "o" / "person.png.json").read_text())
    assert rec["box"] == [100, 10, 200, 70] and rec["image"].endswith("person.png")
    # the crop: side 1.3 x 100 px about the box centre (150, 40) -> 320 px
    A = np.array(rec["image_to_crop_affine"])
    np.testing.assert_allclose(A @ np.array([149.5, 39.5, 1.0]), [159.5, 159.5], atol=1e-6)
    panel = cv2.imread(str(tmp_path / "o" / "person.png.png"))
    # the crop's columns right of the image's edge (x >= 160 -> u >= 159.5 + 10.5 * 320 / 130)
    u = int(np.ceil(159.5 + (160 - 149.5) * 320 / 130)) + 2
    assert panel[40:, u:320].max() == 0 and panel[40:300, 20:u - 4].std() > 20


def test_the_shipped_constant_baseline_is_a_fresh_computation():
    from nbf.baseline import (BASELINE_DRAWS, BASELINE_SEED, compute_training_means,
                              training_means)

    shipped = training_means()
    fresh = compute_training_means(BASELINE_DRAWS, BASELINE_SEED, "train")
    for a, b in zip(shipped, fresh):  # float64 digits written with repr: read back exactly
        assert np.array_equal(a, b)
