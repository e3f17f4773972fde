"""VGG convolutional trunks with torchvision's module indices, so that official state dicts
(`features.N.weight`, `features.N.running_mean`, ...) load without renaming.

Used by NetVLAD (VGG16 up to conv5_3) and RoMa (VGG19-BN, first 40 modules)."""

from __future__ import annotations

from torch import nn

# torchvision's configurations: channel counts, "M" = 2x2 max pooling.
CFGS: dict[str, list[int | str]] = {
    "A": [64, "M", 128, "M", 256, 256, "M", 512, 512, "M", 512, 512, "M"],
    "B": [64, 64, "M", 128, 128, "M", 256, 256, "M", 512, 512, "M", 512, 512, "M"],
    "D": [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"],
    "E": [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M", 512, 512, 512, 512, "M"],
}
NAME_TO_CFG = {"vgg11": "A", "vgg13": "B", "vgg16": "D", "vgg19": "E"}


def build_vgg(cfg_name: str, batch_norm: bool = False, num_layers: int | None = None) -> nn.Sequential:
    """torchvision's `vgg*.features`, optionally truncated to its first `num_layers` modules.

    cfg_name: "vgg11" | "vgg13" | "vgg16" | "vgg19" or torchvision's letters "A" | "B" | "D" | "E".
    batch_norm: the `_bn` variants (Conv, BatchNorm, ReLU per conv; indices shift accordingly).
    num_layers: keep `features[:num_layers]` (e.g. 40 for RoMa's VGG19-BN, 30 for VGG16 up to conv5_3's ReLU).
    """
    key = NAME_TO_CFG.get(cfg_name.lower(), cfg_name.upper())
    if key not in CFGS:
        raise ValueError(f"unknown VGG configuration {cfg_name!r}; expected one of {sorted(NAME_TO_CFG)}")
    layers: list[nn.Module] = []
    in_channels = 3
    for v in CFGS[key]:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
            continue
        layers.append(nn.Conv2d(in_channels, v, kernel_size=3, padding=1))
        if batch_norm:
            layers.append(nn.BatchNorm2d(v))
        layers.append(nn.ReLU(inplace=True))
        in_channels = v
    if num_layers is not None:
        if not 0 < num_layers <= len(layers):
            raise ValueError(f"num_layers must be in 1..{len(layers)} for {cfg_name}, got {num_layers}")
        layers = layers[:num_layers]
    return nn.Sequential(*layers)
