"""MegaLoc (Berton & Masone, 2025): DINOv2 ViT-B/14 + SALAD aggregation + a linear projection to 8448 dims.

Loads the official torch-hub checkpoint (`megaloc.torch`, a plain state dict of `MegaLocModel`):
`backbone.model.*` (DINOv2 ViT-B/14, official key layout, see `dinov2.py`),
`aggregator.agg.token_features.{0,2}` (Linear 768-512-256), `aggregator.agg.cluster_features.{0,3}` and
`aggregator.agg.score.{0,3}` (1x1 convs 768-512-256 / 768-512-64), `aggregator.agg.dust_bin` (scalar),
`aggregator.linear` (64 * 256 + 256 -> 8448).

The position embedding is interpolated for one patch grid at export time, so the graph has a fixed input
size (resize policy "fixed"); the Sinkhorn normalisers depend on the token count and are constants there too.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from imloc.core.errors import ModelError
from imloc.export.models.dinov2 import DinoVisionTransformer, load_checked, read_checkpoint
from imloc.export.models.retrieval_common import ImageNetNorm, l2n, resize_policy, retrieval_spec
from torch import nn

default_conf = {
    "num_clusters": 64,
    "cluster_dim": 256,
    "token_dim": 256,
    "mlp_dim": 512,
    "descriptor_dim": 8448,
    "sinkhorn_iterations": 3,
    "resize": resize_policy("fixed", (448, 336), multiple=14),  # 32 x 24 patches; sides must be multiples of 14
}


def log_optimal_transport(scores: torch.Tensor, dust_bin: torch.Tensor, iterations: int) -> torch.Tensor:
    """SALAD's Sinkhorn in log space: scores [B, m, n] plus a dustbin row -> log assignment [B, m + 1, n].

    Source masses are 1/(n+m) per cluster and (n-m)/(n+m) for the dustbin, target masses 1/(n+m) per token
    (as SALAD's `get_matching_probs`); the result is shifted by log(n+m) like the original."""
    b, m, n = scores.shape
    s = torch.cat([scores, dust_bin.reshape(1, 1, 1).expand(b, 1, n)], dim=1)
    norm = -math.log(n + m)
    log_a = torch.full((1, m + 1), norm, dtype=scores.dtype)
    log_a[0, -1] = norm + math.log(n - m)
    log_b = torch.full((1, n), norm, dtype=scores.dtype)
    u = torch.zeros_like(s[:, :, 0])
    v = torch.zeros_like(s[:, 0, :])
    for _ in range(iterations):
        u = log_a - torch.logsumexp(s + v.unsqueeze(1), dim=2)
        v = log_b - torch.logsumexp(s + u.unsqueeze(2), dim=1)
    return s + u.unsqueeze(2) + v.unsqueeze(1) - norm


class SALAD(nn.Module):
    def __init__(self, num_channels=768, num_clusters=64, cluster_dim=256, token_dim=256, mlp_dim=512, iterations=3):
        super().__init__()
        self.num_clusters, self.iterations = num_clusters, iterations
        self.token_features = nn.Sequential(nn.Linear(num_channels, mlp_dim), nn.ReLU(), nn.Linear(mlp_dim, token_dim))
        # index 1 is dropout in training; Identity keeps the official indices 0 and 3
        self.cluster_features = nn.Sequential(nn.Conv2d(num_channels, mlp_dim, 1), nn.Identity(), nn.ReLU(),
                                              nn.Conv2d(mlp_dim, cluster_dim, 1))
        self.score = nn.Sequential(nn.Conv2d(num_channels, mlp_dim, 1), nn.Identity(), nn.ReLU(),
                                   nn.Conv2d(mlp_dim, num_clusters, 1))
        self.dust_bin = nn.Parameter(torch.tensor(1.0))

    def forward(self, features: torch.Tensor, token: torch.Tensor) -> torch.Tensor:
        """features [B, C, h, w], token [B, C] -> [B, m * l + g], L2-normalised."""
        f = self.cluster_features(features).flatten(2)  # [B, l, n]
        p = self.score(features).flatten(2)  # [B, m, n]
        if p.shape[2] <= self.num_clusters:
            raise ModelError(f"MegaLoc needs more than {self.num_clusters} patches, got {p.shape[2]}")
        p = torch.exp(log_optimal_transport(p, self.dust_bin, self.iterations))[:, :-1]
        agg = l2n(torch.einsum("bln,bmn->blm", f, p), dim=1).flatten(1)  # cluster-dim-major, as the original
        return l2n(torch.cat([l2n(self.token_features(token), dim=-1), agg], dim=-1), dim=-1)


class _FixedGridViT(DinoVisionTransformer):
    """While tracing, the patch grid arrives as 0-d tensors, which miss the eager position-embedding cache
    (keyed by ints); the graph has a fixed size anyway, so the grid is read as ints."""

    def interpolated_pos_embed(self, grid_h, grid_w) -> torch.Tensor:
        return super().interpolated_pos_embed(int(grid_h), int(grid_w))


class DINOv2Backbone(nn.Module):
    """Holds the ViT as `.model` (checkpoint keys `backbone.model.*`); returns patch features and the class token."""

    def __init__(self):
        super().__init__()
        self.model = _FixedGridViT({"arch": "vitb14"})

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.model({"image": x})
        gh, gw = out["grid"]
        patches = out["x_norm_patchtokens"]
        f = patches.reshape(patches.shape[0], gh, gw, patches.shape[-1]).permute(0, 3, 1, 2)
        return f, out["x_norm_clstoken"]


class Aggregator(nn.Module):
    def __init__(self, conf: dict):
        super().__init__()
        self.agg = SALAD(768, conf["num_clusters"], conf["cluster_dim"], conf["token_dim"], conf["mlp_dim"],
                         conf["sinkhorn_iterations"])
        self.linear = nn.Linear(conf["num_clusters"] * conf["cluster_dim"] + conf["token_dim"], conf["descriptor_dim"])

    def forward(self, f: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.linear(self.agg(f, t))


class MegaLoc(nn.Module):
    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = conf = {**default_conf, **(conf or {})}
        w, h = conf["resize"]["size"]
        if w % 14 or h % 14:
            raise ModelError(f"MegaLoc input size must be multiples of 14, got {w}x{h}")
        self.normalize = ImageNetNorm()
        self.backbone = DINOv2Backbone()
        self.aggregator = Aggregator(conf)
        self.descriptor_dim = conf["descriptor_dim"]

    def forward(self, data: dict) -> dict:
        """data: {"image": [B, 3, H, W] RGB in [0, 1], H and W multiples of 14} -> {"descriptor": [B, 8448]}"""
        f, t = self.backbone(self.normalize(data["image"]))
        return {"descriptor": l2n(self.aggregator(f, t))}


def load_megaloc(checkpoint: str | Path | dict[str, torch.Tensor], conf: dict | None = None) -> MegaLoc:
    """MegaLoc from the official checkpoint file or a state dict, in eval mode."""
    state = checkpoint if isinstance(checkpoint, dict) else read_checkpoint(checkpoint, "MegaLoc")
    linear = state.get("aggregator.linear.weight")
    if linear is None or linear.ndim != 2:
        first = ", ".join(list(state)[:5])
        raise ModelError(f"MegaLoc checkpoint lacks aggregator.linear.weight; its first keys: {first}")
    conf = {**(conf or {}), "descriptor_dim": int(linear.shape[0])}
    return load_checked(MegaLoc(conf), state, "MegaLoc").eval()


SPEC = retrieval_spec(
    "megaloc",
    lambda conf, weights: load_megaloc(weights, {"resize": conf["resize"]}),
    default_conf,
    "MegaLoc DINOv2 ViT-B/14 + SALAD (official megaloc.torch checkpoint)",
)
