"""ResNet trunks (Bottleneck variants: 50/101/152) with torchvision's key layout.

`build_resnet_trunk` returns what CosPlace/EigenPlaces build as `nn.Sequential(*list(resnet.children())[:-2])`:
children 0 conv1, 1 bn1, 2 relu, 3 maxpool, 4-7 layer1-4, so their checkpoints' `backbone.4.0.conv1.weight`
style keys load unchanged. `torchvision_to_trunk_keys` renames a torchvision classifier state dict
(`layer1.0.conv1.weight`) to that layout. Stride on the 3x3 conv (torchvision's "ResNet v1.5").
"""

from __future__ import annotations

import torch
from torch import nn

BLOCKS = {50: (3, 4, 6, 3), 101: (3, 4, 23, 3), 152: (3, 8, 36, 3)}
TRUNK_CHILDREN = ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4")


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, in_channels: int, planes: int, stride: int = 1):
        super().__init__()
        out = planes * self.expansion
        self.conv1 = nn.Conv2d(in_channels, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_channels != out:
            self.downsample = nn.Sequential(nn.Conv2d(in_channels, out, 1, stride=stride, bias=False),
                                            nn.BatchNorm2d(out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + identity)


def build_resnet_trunk(depth: int = 50) -> nn.Sequential:
    """torchvision `resnet{depth}` without avgpool and fc, as an 8-child Sequential; output [B, 2048, H/32, W/32]."""
    if depth not in BLOCKS:
        raise ValueError(f"unsupported ResNet depth {depth}; expected one of {sorted(BLOCKS)}")
    layers: list[nn.Module] = [
        nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False),
        nn.BatchNorm2d(64),
        nn.ReLU(inplace=True),
        nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
    ]
    in_channels = 64
    for i, (blocks, planes) in enumerate(zip(BLOCKS[depth], (64, 128, 256, 512))):
        stage = []
        for b in range(blocks):
            stage.append(Bottleneck(in_channels, planes, stride=2 if (b == 0 and i > 0) else 1))
            in_channels = planes * Bottleneck.expansion
        layers.append(nn.Sequential(*stage))
    return nn.Sequential(*layers)


def torchvision_to_trunk_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """`conv1.weight` -> `0.weight`, `layer3.1.bn2.bias` -> `6.1.bn2.bias`; drops `fc.*`."""
    index = {name: str(i) for i, name in enumerate(TRUNK_CHILDREN)}
    out = {}
    for key, value in state.items():
        head, _, rest = key.partition(".")
        if head in index:
            out[f"{index[head]}.{rest}"] = value
    return out
