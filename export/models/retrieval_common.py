"""Pieces shared by the retrieval networks: ImageNet normalisation inside the graph, GeM pooling,
and the resolution policies the runtime applies before calling a retrieval graph."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ImageNetNorm(nn.Module):
    """[B, 3, H, W] RGB in [0, 1] -> ImageNet-normalised (the ONNX contract keeps normalisation in the graph)."""

    def __init__(self, mean=IMAGENET_MEAN, std=IMAGENET_STD):
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class GeM(nn.Module):
    """Generalised-mean pooling over H, W: [B, C, H, W] -> [B, C, 1, 1]. `p` is a learned [1] parameter
    (key `p`, as in CosPlace/EigenPlaces checkpoints)."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.ones(1) * p)
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.clamp(min=self.eps).pow(self.p).mean(dim=(2, 3), keepdim=True).pow(1.0 / self.p)


def l2n(x: torch.Tensor, dim: int = 1) -> torch.Tensor:
    return F.normalize(x, p=2.0, dim=dim)


def resize_policy(mode: str, size, multiple: int = 1) -> dict:
    """Manifest description of how the runtime sizes images for a retrieval graph.

    mode "longest_side": scale so the longest side is `size` (int), then round each side to `multiple`;
    mode "fixed": resize to `size` = [width, height] regardless of aspect."""
    if mode == "longest_side":
        return {"mode": mode, "size": int(size), "multiple": int(multiple)}
    if mode == "fixed":
        w, h = size
        return {"mode": mode, "size": [int(w), int(h)], "multiple": int(multiple)}
    raise ValueError(f"unknown resize mode {mode!r}")
