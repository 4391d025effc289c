"""One torch ``Dataset`` over any :class:`~nbf.data.formats.AnnotationTable`.

Samples are dicts of tensors with the same keys and shapes for every source (real formats
and the synthetic engine), so datasets can be concatenated and batched together:

image [3, S, S] (normalized RGB) · keypoints2d [14, 3] / smpl_joints2d [24, 3] (crop pixels,
visibility) · keypoints3d [14, 4] / smpl_joints3d [24, 4] (camera frame, metres) · pose [72] ·
betas [10] · transl [3] · K [3, 3] (crop camera) · silhouette (the whole body, occluded
parts included) / part_map / occlusion_mask (occluders in the source and the pipeline's patch)
[S, S] uint8 · surface_map [S, S] int16 (template vertex seen, occluders ignored; −1 on
background and for sources without one) · has_smpl, has_keypoints3d, has_smpl_joints, has_transl, has_camera,
has_silhouette · center [2], box_size, rotation, flipped · index.

Randomness: the generator of sample i is ``np.random.default_rng([seed, epoch, i])``, so a
sample depends only on (seed, epoch, index) — not on worker count or order.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, Optional

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from .errors import DataFormatError
from .formats import AnnotationTable
from .occlusion import Patch
from .pipeline import PipelineConfig, TextureSource, make_raw_sample, process


def read_image(path: str | os.PathLike, source: str = "", index: int = -1,
               flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """``cv2.imread`` with errors that name the file (and the annotation row that wants it)."""
    where = f" (sample {index} of {source})" if source else ""
    if not Path(path).is_file():
        raise DataFormatError(f"image file {path} does not exist{where}")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DataFormatError(f"cannot decode image {path}{where}: corrupt or not an image")
    return img


def to_tensors(sample: Dict[str, np.ndarray]) -> Dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray)
            else torch.tensor(v) for k, v in sample.items()}


class BodyDataset(Dataset):
    """Crops of the rows of an annotation table, through :func:`pipeline.process`."""

    def __init__(self, table: AnnotationTable, config: PipelineConfig = PipelineConfig(),
                 textures: Optional[TextureSource] = None, seed: int = 0):
        self.table = table.validate()
        self.config = config
        self.textures = textures
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.table)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def raw_sample(self, index: int) -> Dict[str, np.ndarray]:
        t = self.table
        img = read_image(t.image_paths[index], t.source, index)
        sil = part = None
        if t.mask_paths is not None:
            sil = (read_image(t.mask_paths[index], t.source, index, cv2.IMREAD_GRAYSCALE) > 0
                   ).astype(np.uint8)
        if t.part_paths is not None:
            part = read_image(t.part_paths[index], t.source, index, cv2.IMREAD_GRAYSCALE)
        occ = None
        if t.occluder_paths is not None:
            occ = (read_image(t.occluder_paths[index], t.source, index, cv2.IMREAD_GRAYSCALE)
                   > 0).astype(np.uint8)
        opt = lambda a: None if a is None else a[index]  # noqa: E731
        return make_raw_sample(
            img, t.center[index], float(t.box_size[index]), keypoints2d=t.keypoints2d[index],
            pose=t.pose[index] if t.has_smpl[index] > 0 else None, betas=t.betas[index],
            keypoints3d=opt(t.keypoints3d), smpl_joints2d=opt(t.smpl_joints2d),
            smpl_joints3d=opt(t.smpl_joints3d), transl=opt(t.transl), focal=opt(t.focal),
            principal_point=opt(t.principal_point), silhouette=sil, part_map=part,
            occlusion_mask=occ)

    def get(self, index: int, patch: Optional[Patch] = None) -> Dict[str, torch.Tensor]:
        """Sample ``index``, optionally with a forced occlusion patch (AdvOcc)."""
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        rng = np.random.default_rng([self.seed, self.epoch, index])
        out = process(self.raw_sample(index), self.config, rng, self.textures, patch)
        out["index"] = np.int64(index)
        return to_tensors(out)

    def __getitem__(self, index: int) -> Dict[str, torch.Tensor]:
        return self.get(index)
