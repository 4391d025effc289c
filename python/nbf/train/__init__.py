"""Training: losses, the configuration, checkpoints and the trainer behind ``nbf train``
(docs/method.md section 5).

Layering: ``config`` (typed dataclasses, file loading), ``losses`` (stateless terms),
``checkpoint`` (atomic, checksummed files), ``labels`` (per-pixel labels of a batch),
``data`` (datasets and the resumable sampler; the only module that imports ``nbf.data``),
``plot`` (the loss curve), ``trainer`` (the loop, DDP). Uses ``nbf.model``, ``nbf.nbv``,
``nbf.body``; inference code never imports this package.
"""

from .checkpoint import CheckpointError, export_pretrained, load_checkpoint, save_checkpoint
from .config import (DataSettings, LossSettings, NBVSettings, OptimSettings, TrainConfig,
                     config_from_dict, load_config)
from .trainer import Trainer, train

__all__ = ["TrainConfig", "NBVSettings", "DataSettings", "LossSettings", "OptimSettings",
           "load_config", "config_from_dict", "Trainer", "train", "CheckpointError",
           "save_checkpoint", "load_checkpoint", "export_pretrained"]
