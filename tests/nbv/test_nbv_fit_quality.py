"""The NBV's defaults fit the mesh at the feature-map resolution (issue: kernels that fit):
soft-silhouette IoU >= 0.8 and heaviest-slot correspondence within the 1-ring >= 90 %, on
synthetic template people at their ground-truth pose."""

import numpy as np
import pytest
import torch

from nbf.body import load_template
from nbf.data import SynthConfig, SynthPeople
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.quality import fit_quality
from nbf.nbv.volume import RenderSettings

NUM = 8  # pooled: per-sample correspondence varies by a few points


@pytest.fixture(scope="module")
def bm():
    return load_template()


@pytest.fixture(scope="module")
def samples(bm):
    synth = SynthPeople(SynthConfig(num_samples=NUM, seed=1), bm)
    rs = [synth.render(i) for i in range(NUM)]
    return {k: torch.from_numpy(np.stack([r[k] for r in rs]))
            for k in ("pose", "betas", "transl", "K", "surface_map")}


def _quality(nbv, s):
    return fit_quality(nbv, s["pose"], s["betas"], s["transl"], s["K"], s["surface_map"])


def test_defaults_meet_the_targets(bm, samples):
    q = _quality(NeuralBodyVolume.from_body_model(bm), samples)
    assert q.iou >= 0.80, q
    assert q.heaviest_ring >= 0.90, q
    assert q.coverage > 0.95, q  # no holes inside the silhouette


def test_the_old_defaults_did_not(bm, samples):
    """The measurement can fail: round, surface-centred, spacing-sized kernels overflow."""
    old = NeuralBodyVolume.from_body_model(bm, spacing_scale=0.5, flatten=1.0, inset=0.0,
                                           render_settings=RenderSettings(cutoff=4.605))
    q = _quality(old, samples)
    assert q.iou < 0.7 and q.heaviest_ring < 0.87, q


def test_release_precision_stays_an_option(bm):
    nbv = NeuralBodyVolume.from_body_model(bm, precision="constant")
    assert torch.equal(nbv.rest_precisions, 4000.0 * torch.eye(3).expand(858, 3, 3))
    # on the vertices, as the release
    assert torch.equal(nbv.rest_means, bm.v_template[nbv.kernel_vertex].double().float())


def test_correspondence_split_partitions_the_silhouette(bm, samples):
    """Uniform and mixed pixels partition the silhouette, so their shares recombine to the
    pooled figure; the mixed ones (outlines, a limb over the torso) are the harder ones."""
    q = _quality(NeuralBodyVolume.from_body_model(bm), samples)
    assert 0.3 < q.uniform_share < 0.95, q
    pooled = q.uniform_share * q.heaviest_ring_uniform \
        + (1 - q.uniform_share) * q.heaviest_ring_mixed
    # the three shares are float32 ratios of pixel counts (~10⁴ pixels): 1e-5 is rounding
    assert abs(pooled - q.heaviest_ring) < 1e-5, (pooled, q)
    assert q.heaviest_ring_mixed < q.heaviest_ring_uniform, q
