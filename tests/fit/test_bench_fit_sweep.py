"""experiments/fit_sweep.py: every variant is a valid `nbf eval` argument list, its FitConfig is the
one `nbf eval` builds from those arguments, and only the release row is the release."""

import dataclasses
import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from nbf.cli import build_parser
from nbf.eval.evaluation import fit_config
from nbf.fit.fitter import RELEASE_FIT, FitConfig

ROOT = Path(__file__).resolve().parents[2]


def _module():
    saved = list(sys.path)  # the script puts bench/ on the path for bench/_meta.py
    try:
        spec = importlib.util.spec_from_file_location("fit_sweep", ROOT / "experiments" / "fit_sweep.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path[:] = saved
    return mod


MOD = _module()


@pytest.mark.parametrize("name", list(MOD.VARIANTS))
def test_variant_is_what_nbf_eval_builds(name):
    args = MOD.VARIANTS[name]
    ns = build_parser().parse_args(["eval", "--out", "unused"] + args)  # nbf eval accepts them
    expected = dataclasses.replace(fit_config(ns.fit_steps, ns.fit_schedule),
                                   **dict(ns.fit_option), cuda_graph=False)
    got = MOD.variant_config(args, torch.device("cpu"))
    assert got == expected
    release = dataclasses.replace(RELEASE_FIT, cuda_graph=False)
    assert (got == release) == (name == "release")
    assert (got == dataclasses.replace(FitConfig(), cuda_graph=False)) == (name == "default")


def test_named_variants_change_what_they_say():
    cpu = torch.device("cpu")
    only = MOD.variant_config(MOD.VARIANTS["orient_transl_only"], cpu)
    assert [s.steps for s in only.stages] == [40, 0]
    anchor = MOD.variant_config(MOD.VARIANTS["anchor_1_0.1"], cpu)
    assert (anchor.anchor_orient_weight, anchor.anchor_pose_weight) == (1.0, 0.1)
    assert MOD.variant_config(MOD.VARIANTS["two_hypotheses"], cpu).two_hypotheses is True
    assert MOD.variant_config(MOD.VARIANTS["no_flip_check"], cpu).flip_check is False
    # on CUDA the graph stays on, as in nbf eval
    assert MOD.variant_config([], torch.device("cuda")).cuda_graph == FitConfig().cuda_graph
