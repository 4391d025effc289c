"""``NBFNet``: the U-Net feature extractor and the regression head in one module."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

import torch
from torch import nn

from .head import IterativeRegressor
from .unet import UNet, load_backbone_weights

PRETRAINED_PATH = Path(__file__).parent / "assets" / "nbf_net.pt"
PRETRAINED_FORMAT = "nbf-pretrained"


@dataclass(frozen=True)
class NetConfig:
    """The network's architecture.

    backbone_depth: ResNet depth, 18, 34 or 50 (docs/method.md: 50 in the paper and release).
    feature_dim: D, channels of the unit feature map (paper 64, release 128).
    encoder_stages: 4 (layer1–layer4) or 3 (no layer4: a quarter of ResNet-18's parameters).
    decoder_channels: decoder widths, deepest first (``encoder_stages − 1``); empty: default.
    head_hidden: width of the regressor's two hidden layers.
    head_iterations: refinement iterations of the regressor.
    head_grid: cells a side each map is average-pooled to for the regressor (1: global pool).
    backbone_weights: optional torchvision-format ImageNet state dict for the backbone.
    context_layers: transformer blocks of the global-context stage on the bottleneck
        (``nbf.model.context``; 0: none, the convolutional U-Net alone).
    context_dim: token width of the context stage (a multiple of 4 and of context_heads).
    context_heads: attention heads of the context stage.
    decoder_context: every decoder stage also attends to the context stage's tokens
        (cross-attention, ``nbf.model.context.DecoderContext``; needs context_layers ≥ 1). Its
        output projections start at zero, so a network grown from one without it starts
        computing what that one did.
    """

    backbone_depth: int = 18
    feature_dim: int = 64
    encoder_stages: int = 4
    decoder_channels: Tuple[int, ...] = ()
    head_hidden: int = 1024
    head_iterations: int = 3
    head_grid: int = 1
    backbone_weights: Optional[str] = None
    context_layers: int = 0
    context_dim: int = 256
    context_heads: int = 8
    decoder_context: bool = False


@dataclass(frozen=True)
class NetOutput:
    """features [B, D, H/4, W/4] unit per pixel (float32); pose6d [B, 24, 6] (first two
    columns, ``nbf.body.rotations``); betas [B, 10]; cam [B, 3] weak-perspective (s, tx, ty)."""

    features: torch.Tensor
    pose6d: torch.Tensor
    betas: torch.Tensor
    cam: torch.Tensor


class NBFNet(nn.Module):
    """image [B, 3, H, W] (ImageNet-normalised RGB; 320 × 320 in the method) → NetOutput.

    On CUDA the forward runs under bf16 autocast (``use_autocast``, default True) with
    channels-last activations (move the module with ``.to(memory_format=torch.channels_last)``
    too for the full gain); on the CPU it runs in float32. The outputs are float32 either way.
    """

    def __init__(self, config: NetConfig = NetConfig()):
        super().__init__()
        self.config = config
        self.use_autocast = True
        self.unet = UNet(config.backbone_depth, config.feature_dim, config.encoder_stages,
                         config.decoder_channels or None, config.context_layers,
                         config.context_dim, config.context_heads, config.decoder_context)
        maps = (self.unet.bottleneck_channels,) + tuple(self.unet.decoder_channels)
        self.head = IterativeRegressor(maps, config.head_hidden, config.head_iterations,
                                       config.head_grid)
        if config.backbone_weights:
            load_backbone_weights(self.unet, config.backbone_weights)

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    def forward(self, image: torch.Tensor) -> NetOutput:
        ctx = contextlib.nullcontext()
        if image.is_cuda:
            image = image.contiguous(memory_format=torch.channels_last)
            if self.use_autocast:
                ctx = torch.autocast("cuda", dtype=torch.bfloat16)
        with ctx:
            u = self.unet(image)
            pose, betas, cam = self.head((u.bottleneck,) + u.decoder)
        return NetOutput(features=u.features, pose6d=pose, betas=betas, cam=cam)


def net_config_from_dict(d: dict) -> NetConfig:
    d = dict(d)
    d["decoder_channels"] = tuple(d.get("decoder_channels", ()))
    d["backbone_weights"] = None  # the weights are in the file already
    return NetConfig(**d)


def read_pretrained(path: str | os.PathLike | None = None, map_location="cpu") -> dict:
    """The contents of a file written by ``nbf.train.checkpoint.export_pretrained`` (default:
    the one inside the package), its ``net`` and ``bank`` tensors in float32. Raises
    FileNotFoundError when there is none, ValueError when it is another kind of file."""
    path = Path(path) if path is not None else PRETRAINED_PATH
    if not path.is_file():
        raise FileNotFoundError(f"no pretrained network at {path}: train one with `nbf train` "
                                "and export it (nbf.train.checkpoint.export_pretrained)")
    blob = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != PRETRAINED_FORMAT:
        raise ValueError(f"{path} is not an nbf pretrained network file")
    for part in ("net", "bank"):
        blob[part] = {k: v.float() if v.is_floating_point() else v for k, v in blob[part].items()}
    return blob


def load_pretrained(path: str | os.PathLike | None = None, map_location="cpu"):
    """The shipped network and feature bank: ``(NBFNet, FeatureBank)`` in eval mode.

    ``path``: a file written by ``nbf.train.checkpoint.export_pretrained`` (default: the one
    inside the package). Raises FileNotFoundError when there is none.
    """
    return pretrained_from_blob(read_pretrained(path, map_location))


def pretrained_from_blob(blob: dict):
    """``(NBFNet, FeatureBank)`` in eval mode, float32, from a network file's contents
    (``read_pretrained``'s, or the file's ``torch.load`` with its tensors as stored)."""
    from .bank import FeatureBank

    net = NBFNet(net_config_from_dict(blob["net_config"]))
    net.load_state_dict(blob["net"], strict=True)  # copies into the float32 parameters
    bank = FeatureBank.from_state_dict(blob["bank"])
    return net.eval(), bank.eval()
