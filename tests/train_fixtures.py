"""Tiny training setups shared by the training tests: small crops, a 100-kernel NBV, a
narrow decoder, and cached synthetic samples so that no test re-renders people."""

from __future__ import annotations

import dataclasses
import functools

from torch.utils.data import Dataset

from nbf.model import NetConfig
from nbf.train import TrainConfig
from nbf.train.config import DataSettings, NBVSettings, OptimSettings

TINY_KERNELS = 100
# ResNet-18 without layer4 (2.8 M instead of 11.2 M parameters): the optimiser step and the
# backward dominate a CPU step at these sizes.


def tiny_config(crop: int = 32, **overrides) -> TrainConfig:
    cfg = TrainConfig(
        model=NetConfig(backbone_depth=18, feature_dim=8, encoder_stages=3, decoder_channels=(16, 16),
                        head_hidden=32),
        nbv=NBVSettings(num_kernels=TINY_KERNELS),
        data=DataSettings(crop_size=crop, workers=0, augment=True),
        optim=OptimSettings(lr=1e-3, warmup_steps=1),
        steps=4, batch_size=2, log_every=1, checkpoint_every=2, amp=False, device="cpu")
    return dataclasses.replace(cfg, **overrides)


class CachedSamples(Dataset):
    """The first ``n`` samples of the synthetic engine at ``crop`` px, rendered once."""

    def __init__(self, crop: int, n: int):
        self.samples = _render(crop, n)

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


@functools.lru_cache(maxsize=4)
def _render(crop: int, n: int):
    from nbf.data import AugmentConfig, PipelineConfig, SynthConfig, SynthPeople

    ds = SynthPeople(SynthConfig(num_samples=n, crop_size=crop, occluder_prob=0.5,
                                 pipeline=PipelineConfig(crop_size=crop, augment=AugmentConfig())))
    return [ds[i] for i in range(n)]
