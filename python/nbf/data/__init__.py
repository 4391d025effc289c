"""Data: the synthetic people engine, the real datasets' loaders, and the crop / augmentation
/ occlusion pipeline.

Layering (each module uses only those above it, plus ``nbf.body`` for the synthetic engine):

* ``errors``, ``skeleton``, ``geometry`` — error type, joint sets and flips, rotations;
* ``textures``, ``occlusion``, ``raster``, ``pose_sampler``, ``appearance`` — building blocks;
* ``formats``, ``formats_wild`` — annotation files → :class:`AnnotationTable`;
* ``pipeline`` — crop / augment / occlude / normalize one raw sample;
* ``dataset`` (:class:`BodyDataset`), ``synth`` (:class:`SynthPeople`) — torch Datasets with
  one sample layout;
* ``preview``, ``progress``, ``export`` — contact sheets and writing a synthetic dataset;
* ``shards`` — pre-rendered synthetic samples in memory-mapped shards (:class:`ShardDataset`).
"""

from .dataset import BodyDataset, read_image
from .errors import DataFormatError
from .export import write_synthetic_dataset
from .formats import AnnotationTable, load_humandata_npz, load_spin_npz, write_spin_npz
from .formats_wild import load_3doh50k_json, load_3dpw_pkl
from .occlusion import (OcclusionConfig, Patch, advocc_grid_size, advocc_patch_size,
                        advocc_patches, advocc_positions)
from .pipeline import AugmentConfig, PipelineConfig, denormalize_image, process
from .pose_sampler import ANGLE_LIMITS_DEG, PoseSampler, PoseSamplerConfig
from . import imgops
from .raster import Fragments, rasterize
from .shards import ShardDataset, write_shards
from .synth import SynthConfig, SynthPeople
from .textures import (DTD_CATEGORIES, DTD_TEST_CATEGORIES, DTD_TRAIN_CATEGORIES,
                       PROCEDURAL_FAMILIES, PROCEDURAL_TEST_FAMILIES, PROCEDURAL_TRAIN_FAMILIES,
                       ImageFolderTextures, ProceduralTextures, dtd_textures, textures_for_split)

__all__ = [
    "ANGLE_LIMITS_DEG", "AnnotationTable", "AugmentConfig", "BodyDataset", "DTD_CATEGORIES",
    "DTD_TEST_CATEGORIES", "DTD_TRAIN_CATEGORIES", "DataFormatError", "Fragments",
    "ImageFolderTextures", "OcclusionConfig", "PROCEDURAL_FAMILIES",
    "PROCEDURAL_TEST_FAMILIES", "PROCEDURAL_TRAIN_FAMILIES", "Patch", "PipelineConfig",
    "PoseSampler", "PoseSamplerConfig", "ProceduralTextures", "ShardDataset", "SynthConfig", "SynthPeople",
    "advocc_grid_size", "advocc_patch_size", "advocc_patches", "advocc_positions", "denormalize_image",
    "dtd_textures", "load_3doh50k_json", "load_3dpw_pkl", "load_humandata_npz",
    "load_spin_npz", "process", "rasterize", "read_image", "write_spin_npz",
    "textures_for_split", "write_shards", "write_synthetic_dataset",
]
