"""experiments/ablation_config.py: an ablation changes only what it names and keeps the main budget."""

import importlib.util
import json
from pathlib import Path

import pytest

from nbf.train.config import TrainConfig, config_from_dict, config_to_dict

ROOT = Path(__file__).resolve().parents[2]


def _module():
    spec = importlib.util.spec_from_file_location("ablation_config",
                                                  ROOT / "experiments" / "ablation_config.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
    return out


@pytest.mark.parametrize("name,changed", [
    ("o1", {"nbv.num_orientations": 1}),
    ("o3", {"nbv.orientation_scheme": "release", "nbv.num_orientations": 3}),
    ("nocontrast", {"loss.contrastive": False}),
])
def test_ablation_changes_only_its_keys_and_drops_the_budget(name, changed):
    mod = _module()
    # a main run that a time budget stopped at 482 of its configured steps
    main = config_to_dict(TrainConfig(steps=482, batch_size=32, time_budget_s=6000.0))
    before = json.dumps(main, sort_keys=True)
    abl = mod.ablation_config(main, name, workers=3)
    cfg = config_from_dict(abl)  # loads as a TrainConfig
    assert cfg.steps == 482 and cfg.batch_size == 32 and cfg.time_budget_s == 0.0
    flat_main = _flat(main)
    diff = {k: v for k, v in _flat(abl).items() if flat_main[k] != v}
    assert diff == {**changed, "time_budget_s": 0.0, "data.workers": 3}
    assert json.dumps(main, sort_keys=True) == before  # the main record is left as it was


def test_unknown_ablation_and_foreign_records_are_refused():
    mod = _module()
    main = config_to_dict(TrainConfig())
    with pytest.raises(ValueError, match="ablation must be one of"):
        mod.ablation_config(main, "o2")
    del main["nbv"]["num_orientations"]
    with pytest.raises(ValueError, match="nbv.num_orientations"):
        mod.ablation_config(main, "o1")


def test_a_fine_tuned_main_run_is_refused():
    """A main run that started from a network (nbf train --init) cannot be matched by an
    ablation: its record names the init, and ablation_config refuses it before any training."""
    mod = _module()
    main = config_to_dict(TrainConfig(steps=482, init="shipped"))
    with pytest.raises(ValueError, match="fine-tuned init='shipped'"):
        mod.ablation_config(main, "o1")
    main["init"] = None  # the same record from scratch is accepted
    assert mod.ablation_config(main, "o1")["nbv"]["num_orientations"] == 1


@pytest.mark.parametrize("name", ["o1", "o3", "nocontrast"])
def test_committed_ablation_records_are_the_main_record_with_one_change(name):
    """Each committed ablation run trained what ablation_config makes from the shipped
    network's record, and its train.toml is that config (so the docs' commands remake it)."""
    from nbf.train.config import load_config
    mod = _module()
    results = ROOT / "experiments" / "results"
    # records loaded as configs: a field added since they were written takes its default
    def record(path):
        return config_to_dict(config_from_dict(json.loads(path.read_text())))

    main = record(results / "nbf_net" / "config.json")
    ran = record(results / f"nbf_net_{name}" / "config.json")
    assert _flat(ran) == _flat(mod.ablation_config(main, name))
    toml = config_to_dict(load_config(results / f"nbf_net_{name}" / "train.toml"))
    assert _flat(json.loads(json.dumps(toml))) == _flat(ran)
