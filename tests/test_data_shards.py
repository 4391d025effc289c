"""Pre-rendered shards of the synthetic engine: write / read round trip, the loader against the
engine, crash safety, clear errors; and batch collation of every sample key."""

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from nbf.data import BodyDataset, PipelineConfig, SynthConfig, SynthPeople, load_spin_npz
from nbf.data.export import write_synthetic_dataset

body_pkg = pytest.importorskip("nbf.body")

CROP = 64
#: keys that hold one number per sample: they must batch to [B]
SCALAR_KEYS = ("has_smpl", "has_keypoints3d", "has_smpl_joints", "has_transl", "has_camera",
               "has_silhouette", "box_size", "rotation", "flipped", "index")


@pytest.fixture(scope="module")
def body():
    return body_pkg.load_template()


def _config(**kw):
    return SynthConfig(num_samples=6, seed=3, crop_size=CROP,
                       pipeline=PipelineConfig(crop_size=CROP), **kw)


def _assert_collates_per_key(samples):
    batch = default_collate(samples)
    assert set(batch) == set(samples[0])
    for key, value in batch.items():
        assert value.shape == (len(samples),) + samples[0][key].shape, key
    for key in SCALAR_KEYS:
        assert samples[0][key].shape == () and batch[key].shape == (len(samples),), key


def test_every_key_collates_to_batch_by_sample_shape(tmp_path, body):
    synth = SynthPeople(_config(), body)
    _assert_collates_per_key([synth[0], synth[1]])
    ann = write_synthetic_dataset(tmp_path / "spin", 2, 0, _config(), body_model=body,
                                  preview_count=0, show_progress=False)
    real = BodyDataset(load_spin_npz(ann), PipelineConfig(crop_size=CROP))
    _assert_collates_per_key([real[0], real[1]])
    _assert_collates_per_key([real[0], synth[1]])  # the two sources batch together
