"""Training data: the dataset of a config and a sampler that can resume mid-epoch.

The sample order is a pure function of (seed, step, rank): step t on rank r of W reads the
positions t·B·W + r·B … + B − 1 of an endless stream made of one permutation of the dataset
per epoch (the identity for the synthetic engine, whose every index is a new random person).
A resumed run therefore reads exactly the samples the uninterrupted run would have.
"""

from __future__ import annotations

from typing import Iterator, List

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from .config import DataSettings


def build_dataset(cfg: DataSettings) -> Dataset:
    """The training Dataset of ``cfg`` (synthetic engine or a SPIN-style annotation table)."""
    from ..data import AugmentConfig, PipelineConfig
    from ..data.occlusion import OcclusionConfig

    pipeline = PipelineConfig(crop_size=cfg.crop_size,
                              augment=AugmentConfig() if cfg.augment else None,
                              occlusion=OcclusionConfig(cfg.patch_prob, tuple(cfg.patch_size),
                                                        cfg.patch_placement))
    if cfg.source == "synth":
        from ..data import SynthConfig, SynthPeople

        return SynthPeople(SynthConfig(num_samples=cfg.num_samples, seed=cfg.seed,
                                       population=cfg.population, crop_size=cfg.crop_size,
                                       occluder_prob=cfg.occluder_prob, pipeline=pipeline))
    from ..data import BodyDataset, load_spin_npz

    return EpochDataset(BodyDataset(load_spin_npz(cfg.path), pipeline, seed=cfg.seed))


class EpochDataset(Dataset):
    """A table dataset read by stream position: item ``epoch·n + i`` is row i with the
    augmentation stream of that epoch (``BodyDataset.set_epoch``), so each epoch draws new
    augmentations while every (epoch, row) stays reproducible in any worker."""

    epoch_indexed = True

    def __init__(self, base):
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, position: int):
        epoch, i = divmod(int(position), len(self.base))
        self.base.set_epoch(epoch)
        return self.base[i]


class StepSampler(Sampler[List[int]]):
    """Batches of indices for steps ``start_step`` … ``end_step − 1`` (see module docstring).

    shuffle: a new permutation of the dataset each epoch (seeded by (seed, epoch)); False:
    the indices in order, epoch after epoch. epoch_indexed: yield epoch·length + index (for
    :class:`EpochDataset`) instead of the index.
    """

    def __init__(self, length: int, batch_size: int, rank: int, world: int, seed: int,
                 start_step: int, end_step: int, shuffle: bool, epoch_indexed: bool = False):
        if length < 1:
            raise ValueError("the training dataset is empty")
        self.length, self.batch, self.rank, self.world = length, batch_size, rank, world
        self.seed, self.start, self.end, self.shuffle = seed, start_step, end_step, shuffle
        self._perm_epoch, self._perm = -1, None
        self.epoch_indexed = epoch_indexed

    def __len__(self) -> int:
        return max(0, self.end - self.start)

    def _index(self, position: int) -> int:
        epoch, i = divmod(position, self.length)
        if self.shuffle:
            if epoch != self._perm_epoch:
                self._perm = np.random.default_rng([self.seed, epoch]).permutation(self.length)
                self._perm_epoch = epoch
            i = int(self._perm[i])
        return epoch * self.length + i if self.epoch_indexed else i

    def __iter__(self) -> Iterator[List[int]]:
        for step in range(self.start, self.end):
            first = (step * self.world + self.rank) * self.batch
            yield [self._index(p) for p in range(first, first + self.batch)]


def collate(samples):
    """Stack a list of sample dicts (same keys and shapes) into a batch dict."""
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
