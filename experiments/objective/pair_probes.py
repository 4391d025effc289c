"""Pair two truth_probe.py runs on the same images (--save-joints files): per-image MPJPE of
the fit and of the fit from the truth, A minus B, with bootstrap 95 % intervals.

    PYTHONPATH=python python experiments/objective/pair_probes.py A_joints.npz B_joints.npz
"""
import numpy as np, torch
from nbf.metrics import evaluate_joints
def per(d, k):
    return evaluate_joints(torch.from_numpy(d[k]).float(), torch.from_numpy(d["gt"]).float()).per_sample_mpjpe.numpy()
import sys
a, b = np.load(sys.argv[1]), np.load(sys.argv[2])  # two truth_probe.py --save-joints files
rng = np.random.default_rng(0)
def ci(x):
    bs = rng.choice(x, (10000, len(x))).mean(1)
    return "%+.1f (%+.1f … %+.1f), A better on %d of %d" % (x.mean(), *np.percentile(bs, [2.5, 97.5]), (x < 0).sum(), len(x))
assert np.allclose(a["init"], b["init"])
print("fit, A - B:", ci(per(a, "fit") - per(b, "fit")))
print("from truth, A - B:", ci(per(a, "from_truth") - per(b, "from_truth")))
print("fit - init, A:", ci(per(a, "fit") - per(a, "init")), " B:", ci(per(b, "fit") - per(b, "init")))
