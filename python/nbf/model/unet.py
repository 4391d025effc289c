"""The feature extractor: a U-Net on a ResNet backbone (docs/method.md section 4).

Encoder: the ResNet's stem and stages (strides 2, 4, 8, 16, 32), optionally followed by a
global-context stage on the deepest one (``context.GlobalContext``: self-attention over its
cells, so that every feature pixel can see the whole person). Decoder: from the deepest
stage, per stage bilinear ×2 upsampling, concatenation with the encoder stage of that
resolution (skip connection) and two 3×3 conv–BN–ReLU, down to stride 4; a final 1×1
convolution to D channels, unit-normalised per pixel. A 320 × 320 crop gives an 80 × 80 map.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from .context import DecoderContext, GlobalContext
from .resnet import build_resnet, stage_channels

OUTPUT_STRIDE = 4
# keys of a torchvision ResNet state dict that the U-Net does not use: the classifier
CLASSIFIER_KEYS = ("fc.weight", "fc.bias")


def upsample_bilinear(x: torch.Tensor, size) -> torch.Tensor:
    """``F.interpolate(x, size, mode="bilinear", align_corners=False)``. Under torch.compile an
    exact ×2 is written out as shifted copies and weighted sums (each output is 3/4 of its
    nearer input and 1/4 of the next, clamped at the edges), whose backward inductor fuses
    into pointwise kernels; it decomposes the library op's backward into a scatter-add, the
    compiled training step's largest kernel. Eagerly, and for any other size, the library op."""
    h, w = x.shape[-2:]
    if not torch.compiler.is_compiling() or tuple(size) != (2 * h, 2 * w):
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    out = _double(_double(x, -1), -2)
    if x.is_contiguous(memory_format=torch.channels_last):  # the layout the next conv reads
        out = out.contiguous(memory_format=torch.channels_last)
    return out


def _double(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Bilinear ×2 along ``dim`` (align_corners=False): out[2i] = x[i−1]/4 + 3x[i]/4,
    out[2i+1] = 3x[i]/4 + x[i+1]/4, the indices clamped to the ends."""
    n = x.shape[dim]
    prev = torch.cat([x.narrow(dim, 0, 1), x.narrow(dim, 0, n - 1)], dim)
    nxt = torch.cat([x.narrow(dim, 1, n - 1), x.narrow(dim, n - 1, 1)], dim)
    even, odd = 0.25 * prev + 0.75 * x, 0.75 * x + 0.25 * nxt
    d = dim % x.dim()
    return torch.stack([even, odd], d + 1).flatten(d, d + 1)


@dataclass(frozen=True)
class UNetOutput:
    """features [B, D, H/4, W/4] (unit per pixel); decoder [the decoder stages' outputs,
    deepest first, [B, C_i, H/s_i, W/s_i]]; bottleneck [B, C, H/s, W/s] the deepest encoder
    stage."""

    features: torch.Tensor
    decoder: Tuple[torch.Tensor, ...]
    bottleneck: torch.Tensor


def conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class UNet(nn.Module):
    """ResNet-``depth`` U-Net with ``feature_dim`` output channels.

    encoder_stages: 4 uses layer1–layer4 (bottleneck at stride 32); 3 drops layer4 (bottleneck
    at stride 16; a ResNet-18 then has a quarter of the parameters). decoder_channels: one
    width per decoder stage, deepest first (``encoder_stages − 1`` of them). context_layers:
    transformer blocks of the global-context stage on the bottleneck (0: none), of width
    ``context_dim`` with ``context_heads`` heads. decoder_context: each decoder stage's output
    also attends to the context tokens (``context.DecoderContext``, zero-initialised; needs
    context_layers > 0).
    """

    def __init__(self, depth: int = 18, feature_dim: int = 64, encoder_stages: int = 4,
                 decoder_channels: Optional[Tuple[int, ...]] = None, context_layers: int = 0,
                 context_dim: int = 256, context_heads: int = 8, decoder_context: bool = False):
        super().__init__()
        if encoder_stages not in (3, 4):
            raise ValueError(f"encoder_stages must be 3 or 4, got {encoder_stages}")
        if feature_dim < 1:
            raise ValueError(f"feature_dim must be >= 1, got {feature_dim}")
        if context_layers < 0:
            raise ValueError(f"context_layers must be >= 0, got {context_layers}")
        if decoder_context and not context_layers:
            raise ValueError("decoder_context needs context_layers >= 1 (its tokens)")
        n_up = encoder_stages - 1
        decoder_channels = tuple(decoder_channels or (256, 128, 64)[-n_up:])
        if len(decoder_channels) != n_up:
            raise ValueError(f"decoder_channels needs {n_up} widths for {encoder_stages} "
                             f"encoder stages, got {decoder_channels}")
        self.depth, self.encoder_stages = depth, encoder_stages
        self.backbone = build_resnet(depth)
        self.backbone.fc = nn.Identity()  # unused parameters would stall DDP's reducer
        self.backbone.avgpool = nn.Identity()
        if encoder_stages == 3:
            self.backbone.layer4 = nn.Identity()
        chans = stage_channels(depth)[1:1 + encoder_stages]  # layer1 .. deepest
        cin = chans[-1]
        # only when used: a state dict of a network without it has no ``context.*`` keys
        if context_layers:
            self.context = GlobalContext(cin, context_dim, context_layers, context_heads)
        else:
            self.context = None
        stages = []
        for skip, cout in zip(reversed(chans[:-1]), decoder_channels):
            stages.append(nn.Sequential(conv_bn_relu(cin + skip, cout), conv_bn_relu(cout, cout)))
            cin = cout
        self.decoder = nn.ModuleList(stages)
        # only when used, as the context stage: no ``attend.*`` keys otherwise
        if decoder_context:
            self.attend = nn.ModuleList(DecoderContext(c, context_dim)
                                        for c in decoder_channels)
        else:
            self.attend = None
        self.decoder_channels = decoder_channels
        self.bottleneck_channels = chans[-1]
        self.head = nn.Conv2d(cin, feature_dim, 1)

    @property
    def input_multiple(self) -> int:
        """Input sides must be multiples of this (the bottleneck's stride)."""
        return 2 ** (self.encoder_stages + 1)

    def encode(self, x: torch.Tensor) -> Tuple[List[torch.Tensor], Optional[torch.Tensor]]:
        """image → (the encoder stages' outputs, shallowest first, the deepest after the
        context stage; the context tokens [B, h·w, context_dim], None without a context)."""
        b = self.backbone
        x = b.maxpool(b.relu(b.bn1(b.conv1(x))))
        skips = []
        for layer in (b.layer1, b.layer2, b.layer3, b.layer4)[:self.encoder_stages]:
            x = layer(x)
            skips.append(x)
        tokens = None
        if self.context is not None:
            tokens = self.context.tokens(skips[-1])
            skips[-1] = self.context.merge(skips[-1], tokens)
        return skips, tokens

    def forward(self, image: torch.Tensor) -> UNetOutput:
        """image [B, 3, H, W] (H, W multiples of ``input_multiple``) → UNetOutput."""
        m = self.input_multiple
        if image.dim() != 4 or image.shape[1] != 3 or image.shape[2] % m or image.shape[3] % m:
            raise ValueError(f"image must have shape (B, 3, H, W) with H, W multiples of {m}, "
                             f"got {tuple(image.shape)}")
        skips, tokens = self.encode(image)
        x = skips[-1]
        grid = x.shape[-2:]
        outs = []
        for i, (stage, skip) in enumerate(zip(self.decoder, reversed(skips[:-1]))):
            x = upsample_bilinear(x, skip.shape[-2:])
            x = stage(torch.cat([x, skip], dim=1))
            if self.attend is not None:
                x = self.attend[i](x, tokens, grid)
            outs.append(x)
        feats = F.normalize(self.head(x).float(), dim=1)
        return UNetOutput(features=feats, decoder=tuple(outs), bottleneck=skips[-1])


def load_backbone_weights(unet: UNet, path: str | os.PathLike) -> None:
    """Load a torchvision-format ResNet state dict (e.g. ImageNet weights a user has) into
    ``unet.backbone``. The classifier (``fc.*``) is ignored, and ``layer4.*`` too when the
    U-Net has 3 encoder stages; any other missing, unexpected or mis-shaped key is an error."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:
        raise ValueError(f"backbone weights {path}: not a readable torch state dict ({err})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"backbone weights {path}: expected a flat state dict of tensors "
                         "(torchvision format, e.g. torch.save(resnet.state_dict(), FILE))")
    ignored = set(CLASSIFIER_KEYS)
    if unet.encoder_stages == 3:
        ignored |= {k for k in state if k.startswith("layer4.")}
    given = {k: v for k, v in state.items() if k not in ignored}
    want = unet.backbone.state_dict()
    missing = sorted(set(want) - set(given))
    unexpected = sorted(set(given) - set(want))
    shapes = [f"{k}: file {tuple(given[k].shape)} vs model {tuple(want[k].shape)}"
              for k in want if k in given and given[k].shape != want[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[:3]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})")
        if shapes:
            parts.append(f"{len(shapes)} of another shape (e.g. {shapes[:2]})")
        raise ValueError(f"backbone weights {path} do not match a torchvision ResNet-{unet.depth}: "
                         + "; ".join(parts))
    unet.backbone.load_state_dict(given, strict=True)
