"""Zero-padding of convolution channels to multiples of 8 (tensor-core / vector friendly), for the RoMa
refiners' odd channel counts (1377, 1137, 569, ...). Stop-gap until `imloc.export.padding` lands:
each Conv2d becomes Pad -> Conv (zero weights on the extra channels) -> Slice, numerically the same.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


class PaddedConv2d(nn.Module):
    """A Conv2d computed with channel counts padded by zeros; same output as the original."""

    def __init__(self, conv: nn.Conv2d, multiple: int, pad_input: bool = True):
        super().__init__()
        c_in, c_out, g = conv.in_channels, conv.out_channels, conv.groups
        depthwise = g == c_in and g > 1
        if g != 1 and not depthwise:
            raise ValueError(f"padding supports dense and depthwise convs, not groups={g}")
        self.c_in, self.c_out = c_in, c_out
        self.p_in = _round_up(c_in, multiple) if pad_input else c_in
        mult = c_out // c_in if depthwise else 1
        self.p_out = self.p_in * mult if depthwise else _round_up(c_out, multiple)
        self.groups = self.p_in if depthwise else 1
        w = conv.weight.detach()
        weight = torch.zeros(self.p_out, w.shape[1] if depthwise else self.p_in, *w.shape[2:], dtype=w.dtype)
        weight[:c_out, : w.shape[1]] = w
        self.weight = nn.Parameter(weight, requires_grad=False)
        bias = torch.zeros(self.p_out, dtype=w.dtype)
        if conv.bias is not None:
            bias[:c_out] = conv.bias.detach()
        self.bias = nn.Parameter(bias, requires_grad=False)
        self.stride, self.padding, self.dilation = conv.stride, conv.padding, conv.dilation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.p_in != self.c_in:
            x = F.pad(x, (0, 0, 0, 0, 0, self.p_in - self.c_in))
        y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        return y[:, : self.c_out] if self.p_out != self.c_out else y


def pad_conv_channels(module: nn.Module, multiple: int = 8, image_input_channels: tuple[int, ...] = (1, 3)) -> int:
    """Replace, in place, every Conv2d whose channel counts are not multiples of `multiple`.
    Convs reading the image (input channels in `image_input_channels`) keep their input unpadded.
    Returns the number of convs replaced."""
    count = 0
    for name, child in list(module.named_children()):
        if isinstance(child, nn.Conv2d):
            pad_input = child.in_channels not in image_input_channels
            needs = (pad_input and child.in_channels % multiple) or child.out_channels % multiple
            if needs:
                setattr(module, name, PaddedConv2d(child, multiple, pad_input))
                count += 1
        else:
            count += pad_conv_channels(child, multiple, image_input_channels)
    return count
