"""The training data's occlusion patches (data.patch_prob / data.patch_size): the square
occluders of the AdvOcc protocol's kind, drawn into the training crops."""

import numpy as np
import pytest

from nbf.errors import ConfigError
from nbf.train.config import DataSettings, TrainConfig
from nbf.train.data import build_dataset


def _data(**kw):
    base = dict(num_samples=8, crop_size=64, occluder_prob=0.0, augment=False, workers=0)
    base.update(kw)
    return DataSettings(**base)


def test_patches_are_drawn_into_the_crops_with_their_sizes():
    ds = build_dataset(_data(patch_prob=1.0, patch_size=(10, 20)))
    for i in range(4):
        occ = np.asarray(ds[i]["occlusion_mask"]).reshape(64, 64)
        ys, xs = np.nonzero(occ)
        assert len(ys) > 0  # every crop has its square (the centre lies in the crop)
        h, w = ys.max() - ys.min() + 1, xs.max() - xs.min() + 1
        assert h <= 20 and w <= 20 and (h >= 10 or w >= 10 or ys.min() == 0 or xs.min() == 0
                                        or ys.max() == 63 or xs.max() == 63)
    plain = build_dataset(_data())
    assert not np.asarray(plain[0]["occlusion_mask"]).any()  # off by default


@pytest.mark.parametrize("kw, match", [
    (dict(patch_prob=1.5), "patch_prob"),
    (dict(patch_prob=0.5, patch_size=(30, 10)), "patch_size"),
    (dict(patch_prob=0.5, patch_size=(10, 100)), "patch_size"),
    (dict(patch_prob=0.5, patch_size=(10, 20), source="spin", path="x.npz"), "synth"),
])
def test_bad_patch_settings_are_config_errors(kw, match):
    with pytest.raises(ConfigError, match=match):
        TrainConfig(data=_data(**kw))
    TrainConfig(data=_data(patch_size=(30, 10)))  # not read while patches are off
