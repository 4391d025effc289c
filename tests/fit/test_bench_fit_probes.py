"""The fitter's probes stay runnable: the smallest case of the truth probe, the oracle fit and
the sweep, on one test person with a few steps, end to end on the shipped network."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from nbf.model.net import PRETRAINED_PATH

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.skipif(not PRETRAINED_PATH.is_file(), reason="no shipped network")]


def _run(name, argv, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "bench"))  # the scripts import bench/_meta.py
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    monkeypatch.setattr(sys, "argv", [name] + argv)
    mod.main()


def test_truth_probe_on_oracle_features(tmp_path, monkeypatch):
    out = tmp_path / "probe.json"
    _run("truth_probe", ["--num", "1", "--batch", "1", "--oracle", "--fit-steps", "2,2",
                         "--device", "cpu", "--out", str(out)], monkeypatch)
    r = json.loads(out.read_text())
    rows = r["summary"]["rows"]
    assert r["features"] == "oracle" and r["fit_steps"] == "2,2"
    assert set(rows) == {"truth", "init", "fit", "from_truth"}
    # the truth on the template lies about 10 mm from the person (the probe's floor); four
    # steps from it cannot walk far, while the regression init is far off
    assert rows["truth"]["mpjpe_mm"] < 25 and rows["from_truth"]["mpjpe_mm"] < 60
    assert rows["init"]["mpjpe_mm"] > rows["truth"]["mpjpe_mm"]
    assert all(torch.isfinite(torch.tensor(v["loss_median"])) for v in rows.values())


def test_fit_oracle_smallest_case(tmp_path, monkeypatch):
    out = tmp_path / "oracle.json"
    _run("fit_oracle", ["--num", "1", "--batch", "1", "--settings", "clean", "--fit-steps",
                        "2,2", "--device", "cpu", "--out", str(out)], monkeypatch)
    r = json.loads(out.read_text())["settings"]["clean"]
    assert set(r) >= {"init", "fit", "fit_oracle"} and r["fit_oracle"]["n"] == 1
    assert all(0 < r[m]["mpjpe_mm"] < 1000 for m in ("init", "fit", "fit_oracle"))


def test_fit_sweep_smallest_case(tmp_path, monkeypatch):
    out = tmp_path / "sweep.json"
    _run("fit_sweep", ["--num", "1", "--batch-size", "1", "--settings", "clean", "--variants",
                       "flip_check_only", "--device", "cpu", "--out", str(out)], monkeypatch)
    r = json.loads(out.read_text())
    row = r["table"]["clean"]["flip_check_only"]
    # no steps: the fit is the init or its flip, so its paired difference is one image's
    assert row["fit_minus_init_mpjpe_mm"]["n"] == 1 and r["best"] == "flip_check_only"
