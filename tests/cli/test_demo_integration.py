"""Body, data engine and renderer agree: the template's Neural Body Volume, posed with a
synthetic sample's ground truth, lands on that sample's image."""

import cv2
import numpy as np
import torch

from nbf.body import load_template
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.export import limb_colors


def pose_nbv(nbv, sample):
    """The NBV posed with a synthetic sample's ground truth, batch 1."""
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)[None]  # noqa: E731
    pose = t(sample["pose"])
    return nbv(betas=t(sample["betas"]), global_orient=pose[:, :3], body_pose=pose[:, 3:],
               transl=t(sample["transl"]))


def _nbv_image(nbv, sample, size):
    """(rgb, alpha) of the posed NBV rendered in limb colours through the sample's camera."""
    K = np.asarray(sample["K"])
    intr = torch.tensor([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]], dtype=torch.float32)
    r = nbv.render(pose_nbv(nbv, sample), limb_colors(nbv.kernel_limb), intr, (size, size))
    alpha = r.weights.sum(-1, keepdim=True).clamp(max=1.0)[0].numpy()
    return r.features[0].clamp(0, 1).numpy(), alpha, 0.0


def _project(points, K):
    uv = points @ K.T
    return uv[:, :2] / uv[:, 2:]


def test_nbv_posed_with_ground_truth_lands_on_the_synthetic_person():
    bm = load_template()
    nbv = NeuralBodyVolume.from_body_model(bm, num_kernels=858)
    synth = SynthPeople(SynthConfig(num_samples=3, seed=5, occluder_prob=0.0), body_model=bm)
    for i in range(3):
        s = synth.render(i)
        sil = s["silhouette"] > 0
        with torch.no_grad():
            out = pose_nbv(nbv, s)
            _, alpha, _ = _nbv_image(nbv, s, sil.shape[0])
        # Same joints through both paths (float32 projection of ~1e3 px coordinates).
        assert np.abs(_project(out.joints[0].numpy(), s["K"]) - s["smpl_joints2d"][:, :2]).max() < 1e-2
        # Kernel centres are surface points: each projects into the silhouette or onto its
        # border (rasterization decides border pixels by their centres: <= 1.5 px).
        uv = np.clip(np.round(_project(out.means[0].numpy(), s["K"])).astype(int), 0, sil.shape[0] - 1)
        outside = cv2.distanceTransform((~sil).astype(np.uint8), cv2.DIST_L2, 3)[uv[:, 1], uv[:, 0]]
        assert outside.max() <= 1.5, f"sample {i}: a kernel centre {outside.max():.1f} px off the body"
        # The rendered volume covers the person (its fit to the outline is measured at the
        # feature-map resolution in test_nbv_fit_quality); a wrong camera or axis convention
        # would drop the coverage far below.
        covered = alpha[..., 0] > 0.5
        assert (covered & sil).sum() / sil.sum() > 0.97, f"sample {i}"
