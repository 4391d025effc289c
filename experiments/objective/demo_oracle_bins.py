"""nbf demo's oracle problem (the four demo samples, the perturbed start) fitted with another
orientation-bin scheme, both schedules, no flip check:

    PYTHONPATH=python python experiments/objective/demo_oracle_bins.py depth|paper|release [KEY=VALUE ...]
"""
import sys, time, functools, numpy as np, torch
torch.set_num_threads(1)
import nbf.inference.demo as demo
from nbf.nbv import NeuralBodyVolume, OrientationConfig
from nbf.data.demo_samples import load_samples
from nbf.fit import RELEASE_STAGES, TRANSL_STAGES, FitConfig, Fitter
scheme = sys.argv[1]; opts = dict(kv.split("=") for kv in sys.argv[2:])
orig = NeuralBodyVolume.from_body_model.__func__
def fbm(cls, bm, **kw):
    kw.setdefault("orientation", OrientationConfig(scheme, 3 if scheme == "release" else 4))
    return orig(cls, bm, **kw)
NeuralBodyVolume.from_body_model = classmethod(fbm)
samples = load_samples()
o = demo.oracle_problem(samples)
gt = torch.from_numpy(np.stack([s["keypoints3d"] for s in samples])).float()
for name, stages in (("release", RELEASE_STAGES), ("transl", TRANSL_STAGES)):
    cfg = FitConfig(stages=stages, flip_check=False, cuda_graph=False, **{k: float(v) for k, v in opts.items()})
    fit = Fitter(o.nbv, o.bank, o.bg, cfg, body_model=o.body).fit(o.features, o.Kf, o.global_orient, o.body_pose0, o.betas, o.transl0)
    assert o.nbv.orientation.scheme == scheme
    m = demo._metrics(o.init_lsp, fit.joints_lsp, gt)
    print(scheme, opts, name, "init", [round(v, 1) for v in m["init_mpjpe"]], "fit", [round(v, 1) for v in m["fit_mpjpe"]], "mean", round(float(np.mean(m["fit_mpjpe"])), 1), flush=True)
