"""RoMa's convolutional refiners and their local correlation, in plain torch (no custom CUDA kernel).
Key layout `decoder.conv_refiner.{16,8,4,2,1}.*` (block1, hidden_blocks.N, out_conv, disp_emb)."""

from __future__ import annotations

from functools import lru_cache

import torch
import torch.nn.functional as F
from imloc.export.models.roma_common import coords_grid, untraced
from torch import nn


@lru_cache(maxsize=32)
def _window(radius: int, h: int, w: int) -> torch.Tensor:
    """[k, k, 2] offsets (x, y) in normalised units, rows by dy (a cached constant for tracing)."""
    k = 2 * radius + 1
    with untraced():
        gy, gx = torch.meshgrid(
            torch.linspace(-2 * radius / h, 2 * radius / h, k), torch.linspace(-2 * radius / w, 2 * radius / w, k),
            indexing="ij",
        )
        return torch.stack((gx, gy), dim=-1)


def local_correlation(feat0: torch.Tensor, feat1: torch.Tensor, warp: torch.Tensor, radius: int) -> torch.Tensor:
    """Correlation of feat0 with feat1 sampled on a (2r+1)^2 pixel window around `warp`.

    feat0, feat1 [B, C, h, w], warp [B, 2, h, w] in [-1, 1] -> [B, (2r+1)^2, h, w], window index
    dy * (2r+1) + dx, as romatch's native-torch path; sampled one window row at a time to bound memory
    (a whole window at the coarsest scale is C * h * w * 225 floats per pair)."""
    b, c, h, w = feat0.shape
    k = 2 * radius + 1
    windows = _window(radius, int(h), int(w)).to(warp.dtype)
    base = warp.permute(0, 2, 3, 1)  # [B, h, w, 2]
    feat0 = feat0 / c**0.5
    rows = []
    for row in range(k):
        coords = (base[:, :, :, None] + windows[row]).reshape(b, h, w * k, 2)
        sampled = F.grid_sample(feat1, coords, mode="bilinear", padding_mode="zeros", align_corners=False)
        rows.append((feat0[..., None] * sampled.reshape(b, c, h, w, k)).sum(dim=1).permute(0, 3, 1, 2))
    return torch.cat(rows, dim=1)


def _block(in_dim: int, out_dim: int, kernel_size: int, bn_momentum: float) -> nn.Sequential:
    # depthwise conv -> BN -> ReLU -> 1x1 conv (romatch's create_block with dw=True)
    return nn.Sequential(
        nn.Conv2d(in_dim, out_dim, kernel_size, 1, kernel_size // 2, groups=in_dim),
        nn.BatchNorm2d(out_dim, momentum=bn_momentum),
        nn.ReLU(inplace=True),
        nn.Conv2d(out_dim, out_dim, 1, 1, 0),
    )


class ConvRefiner(nn.Module):
    def __init__(
        self,
        in_dim: int,
        hidden_dim: int,
        displacement_emb_dim: int,
        local_corr_radius: int | None = None,
        hidden_blocks: int = 8,
        kernel_size: int = 5,
    ):
        super().__init__()
        self.block1 = _block(in_dim, hidden_dim, kernel_size, 0.01)
        self.hidden_blocks = nn.Sequential(
            *[_block(hidden_dim, hidden_dim, kernel_size, 0.01) for _ in range(hidden_blocks)]
        )
        self.out_conv = nn.Conv2d(hidden_dim, 3, 1, 1, 0)
        self.disp_emb = nn.Conv2d(2, displacement_emb_dim, 1, 1, 0)
        self.local_corr_radius = local_corr_radius

    def forward(self, x: torch.Tensor, y: torch.Tensor, warp: torch.Tensor, scale_factor: float) -> tuple:
        """x, y [B, C, h, w] (image A / B features), warp [B, 2, h, w]
        -> (delta [B, 2, h, w], certainty [B, 1, h, w])."""
        b, _, h, w = x.shape
        x_hat = F.grid_sample(y, warp.permute(0, 2, 3, 1), mode="bilinear", align_corners=False)
        displacement = warp - coords_grid(h, w).to(warp.dtype)[None]
        emb = self.disp_emb((40 / 32 * scale_factor) * displacement)
        parts = [x, x_hat, emb]
        if self.local_corr_radius:
            parts.append(local_correlation(x, y, warp, self.local_corr_radius))
        d = self.hidden_blocks(self.block1(torch.cat(parts, dim=1)))
        d = self.out_conv(d)
        return d[:, :-1], d[:, -1:]
