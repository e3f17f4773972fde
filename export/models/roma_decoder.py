"""RoMa's coordinate decoder: transformer over [GP posterior, features] tokens, classifying each coarse
cell into a 64 x 64 grid of anchor positions (key layout `decoder.embedding_decoder.*`)."""

from __future__ import annotations

import math
from functools import lru_cache

import torch
from imloc.export.models.dinov2 import Block
from imloc.export.models.roma_common import untraced
from torch import nn


class TransformerDecoder(nn.Module):
    def __init__(self, dim: int = 1024, num_blocks: int = 5, num_heads: int = 8, cls_res: int = 64):
        super().__init__()
        # romatch's Block defaults: no qkv bias, no layer scale, LayerNorm eps 1e-5
        self.blocks = nn.Sequential(
            *[Block(dim, num_heads, qkv_bias=False, layer_scale=False, norm_eps=1e-5) for _ in range(num_blocks)]
        )
        self.to_out = nn.Linear(dim, cls_res**2 + 1)
        self.out_dim = cls_res**2 + 1

    def forward(self, gp_posterior: torch.Tensor, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, Cg, h, w], [B, Cf, h, w] -> (class logits [B, cls_res^2, h, w], certainty logits [B, 1, h, w])."""
        x = torch.cat((gp_posterior, features), dim=1)
        b, c, h, w = x.shape
        out = self.to_out(self.blocks(x.reshape(b, c, h * w).permute(0, 2, 1)))
        out = out.permute(0, 2, 1).reshape(b, self.out_dim, h, w)
        return out[:, :-1], out[:, -1:]


@lru_cache(maxsize=4)
def _anchors(res: int) -> torch.Tensor:
    with untraced():
        g = torch.linspace(-1 + 1 / res, 1 - 1 / res, res)
        gy, gx = torch.meshgrid(g, g, indexing="ij")
        return torch.stack((gx, gy), dim=-1).reshape(res * res, 2)  # [res^2, 2]


def cls_to_flow_refine(cls: torch.Tensor) -> torch.Tensor:
    """romatch's cls_to_flow_refine: probability-weighted mean of the best anchor and its 4 neighbours.
    cls [B, C, h, w] logits -> flow [B, 2, h, w].

    Rewrite: the weights p_k / sum(p_k) over the 5 gathered anchors equal a softmax over their 5 logits
    (the full softmax's normaliser cancels), so the 4096-way softmax is skipped."""
    _, c, _, _ = cls.shape
    c = int(c)
    res = round(math.sqrt(c))
    mode = cls.argmax(dim=1)  # [B, h, w]
    index = torch.stack((mode - 1, mode, mode + 1, mode - res, mode + res), dim=1).clamp(0, c - 1)
    weights = torch.gather(cls, 1, index).softmax(dim=1)  # [B, 5, h, w]
    anchors = _anchors(res).to(cls.dtype)[index]  # [B, 5, h, w, 2]
    return (weights[..., None] * anchors).sum(dim=1).permute(0, 3, 1, 2)
