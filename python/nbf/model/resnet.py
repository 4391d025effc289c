"""The ResNet backbone: ``torchvision.models.resnetXX(weights=None)``, or an in-package twin.

The twin is the same architecture with the same module names (``conv1``, ``bn1``,
``layer1.0.downsample.0``, ``fc`` …) and the same initialisation in the same order, so a
torchvision-format state dict loads into either and a seeded build gives the same weights.
It exists because a torchvision wheel whose compiled ops do not match the installed torch
(e.g. PyPI's CUDA-linked torchvision next to a ``+cpu`` torch) fails at ``import torchvision``
even though the ResNet itself is plain Python; the network then still builds.
"""

from __future__ import annotations

import warnings

from torch import nn

# blocks per stage and block type of each supported depth
RESNET_LAYERS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3)}
_WARNED = False


def stage_channels(depth: int) -> tuple[int, int, int, int, int]:
    """Output channels of (stem, layer1, layer2, layer3, layer4) for a depth."""
    e = 4 if depth >= 50 else 1
    return (64, 64 * e, 128 * e, 256 * e, 512 * e)


def build_resnet(depth: int) -> nn.Module:
    """A randomly initialised ResNet-``depth`` (18, 34 or 50), torchvision's if it imports."""
    if depth not in RESNET_LAYERS:
        raise ValueError(f"backbone depth must be one of {sorted(RESNET_LAYERS)}, got {depth}")
    global _WARNED
    try:
        import torchvision.models as tvm
    except ModuleNotFoundError:  # not installed: the twin is the intended fallback, no warning
        return ResNet(depth)
    except Exception as err:  # a broken torchvision install raises RuntimeError, not ImportError
        if not _WARNED:
            warnings.warn(f"nbf.model: torchvision does not import ({type(err).__name__}: {err});"
                          " using the in-package ResNet twin (same architecture and names)",
                          RuntimeWarning, stacklevel=2)
            _WARNED = True
        return ResNet(depth)
    return getattr(tvm, f"resnet{depth}")(weights=None)


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample=None):
        super().__init__()
        self.conv1 = _conv3x3(cin, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample=None):
        super().__init__()
        self.conv1 = _conv1x1(cin, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = _conv1x1(planes, planes * 4)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


class ResNet(nn.Module):
    """torchvision's ResNet (groups 1, width 64, no dilation, 1000-class fc)."""

    def __init__(self, depth: int, num_classes: int = 1000):
        super().__init__()
        block = Bottleneck if depth >= 50 else BasicBlock
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        layers = RESNET_LAYERS[depth]
        self.layer1 = self._make_layer(block, 64, layers[0])
        self.layer2 = self._make_layer(block, 128, layers[1], 2)
        self.layer3 = self._make_layer(block, 256, layers[2], 2)
        self.layer4 = self._make_layer(block, 512, layers[3], 2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(512 * block.expansion, num_classes)
        for m in self.modules():  # torchvision's initialisation, in its order
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def _make_layer(self, block, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(_conv1x1(self.inplanes, planes * block.expansion, stride),
                                       nn.BatchNorm2d(planes * block.expansion))
        layers = [block(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(self.avgpool(x).flatten(1))
