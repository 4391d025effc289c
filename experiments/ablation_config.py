"""The training config of one of the paper's ablations, made from the main run's record.

An ablation model must see what the main model saw: the same network, data, seed, batch and
number of steps. This takes the ``config.json`` a run wrote (``nbf train`` writes it beside its
log; the default, ``experiments/results/nbf_net/config.json``, is the main run's record: the first
CPU network's until the GPU run of experiments/device_train.sh is committed there), changes only
what the ablation names, and fixes the step count to the one the main run finished with (its
time budget, if it had one, is dropped: the ablation trains exactly those steps).

    python experiments/ablation_config.py --ablation o1 --out o1.json [--from config.json] [--workers N]
    nbf train --config o1.json --out runs/o1

Ablations: ``o1`` (one orientation bin: features without 3D-aware orientation), ``o3`` (the
release's orientation scheme, O = 3), ``nocontrast`` (no contrastive term).
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

ABLATIONS = {
    "o1": {"nbv": {"num_orientations": 1}},
    "o3": {"nbv": {"orientation_scheme": "release", "num_orientations": 3}},
    "nocontrast": {"loss": {"contrastive": False}},
}


def ablation_config(main: dict, ablation: str, workers: int | None = None) -> dict:
    """The main run's config dict with ``ablation``'s changes, its final steps, no budget."""
    if ablation not in ABLATIONS:
        raise ValueError(f"ablation must be one of {sorted(ABLATIONS)}, got {ablation!r}")
    if main.get("init"):
        # A fine-tune's budget is its own steps plus everything that trained its init network;
        # an ablation trained from scratch for those steps alone would see less, and one started
        # from the same network would inherit what it ablates (its orientation bins, its
        # contrastive features). Ablate against a main run that started from scratch.
        raise ValueError(f"the main run fine-tuned init={main['init']!r}: its budget includes "
                         "that network's training, so no ablation can match it; ablate against "
                         "a run from scratch (a config without init)")
    cfg = copy.deepcopy(main)
    for section, changes in ABLATIONS[ablation].items():
        for key, value in changes.items():
            if key not in cfg.get(section, {}):
                raise ValueError(f"the config has no {section}.{key}: not a TrainConfig record")
            cfg[section][key] = value
    cfg["time_budget_s"] = 0.0  # no limit
    if workers is not None:
        cfg["data"]["workers"] = workers
    return cfg


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ablation", required=True, choices=sorted(ABLATIONS))
    p.add_argument("--from", dest="source", default="experiments/results/nbf_net/config.json")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    cfg = ablation_config(json.loads(Path(a.source).read_text()), a.ablation, a.workers)
    Path(a.out).write_text(json.dumps(cfg, indent=1) + "\n")
    print(f"{a.out}: {a.ablation}, {cfg['steps']} steps of {cfg['batch_size']} (from {a.source})")


if __name__ == "__main__":
    main()
