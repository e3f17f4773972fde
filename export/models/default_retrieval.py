"""Default retrieval descriptor from shipped weights: pooled XFeat dense features (no training).

XFeat's 64-D dense descriptor map (1/8 resolution) is L2-normalised per location, then pooled over the
whole image and over a 2x2 grid (a spatial pyramid adds coarse layout, which separates views of one
room that see the same materials). Pooling "gem" takes GeM (p=3) of the positive and of the negative
part of each channel separately (XFeat descriptors are signed; a plain GeM would clamp half away);
"mean" takes the signed square root of the channel mean. Each cell's vector is L2-normalised, cells are
concatenated, the result L2-normalised. With the default conf: (1 + 4) cells x 128 = 640 dims.

Measured on 7-Scenes redkitchen (`imloc bench retrieval`): see docs/RESULTS.md, the retrieval table.
"""

from __future__ import annotations

from pathlib import Path

import torch
from imloc.export.models.retrieval_common import l2n, resize_policy, retrieval_spec
from imloc.export.models.xfeat import load_backbone, shipped_weights
from torch import nn

default_conf = {
    "pooling": "gem",  # "gem" (positive/negative GeM, 128 per cell) | "mean" (signed-sqrt mean, 64 per cell)
    "gem_p": 3.0,
    "grid_levels": (1, 2),  # 1 = whole image, 2 = 2x2 cells
    "resize": resize_policy("longest_side", 640, multiple=32),  # XFeat wants sides divisible by 32
}

VARIANTS = {
    "xfeat_gem_pyr": {"pooling": "gem", "grid_levels": (1, 2)},  # the default
    "xfeat_gem": {"pooling": "gem", "grid_levels": (1,)},
    "xfeat_mean_pyr": {"pooling": "mean", "grid_levels": (1, 2)},
}
DEFAULT_NAME = "xfeat_gem_pyr"


class XFeatRetrieval(nn.Module):
    def __init__(self, conf: dict | None = None, weights: str | Path | None = None):
        super().__init__()
        self.conf = conf = {**default_conf, **(conf or {})}
        if conf["pooling"] not in ("gem", "mean"):
            raise ValueError(f"unknown pooling {conf['pooling']!r}")
        self.backbone = load_backbone(weights)
        self.feature_dim = 64
        per_cell = 2 * self.feature_dim if conf["pooling"] == "gem" else self.feature_dim
        self.descriptor_dim = per_cell * sum(g * g for g in conf["grid_levels"])

    def _pool(self, f: torch.Tensor) -> torch.Tensor:
        """[B, C, h, w] -> [B, C'] for one cell, L2-normalised."""
        if self.conf["pooling"] == "gem":
            p = self.conf["gem_p"]
            pos = f.clamp(min=1e-6).pow(p).mean(dim=(2, 3)).pow(1.0 / p)
            neg = (-f).clamp(min=1e-6).pow(p).mean(dim=(2, 3)).pow(1.0 / p)
            v = torch.cat([pos, neg], dim=1)
        else:
            m = f.mean(dim=(2, 3))
            v = torch.sign(m) * m.abs().sqrt()
        return l2n(v)

    def forward(self, data: dict) -> dict:
        """data: {"image": [B, 3, H, W] RGB in [0, 1], H and W multiples of 32} -> {"descriptor": [B, D]}"""
        feats, _, _ = self.backbone(data["image"])
        f = l2n(feats)
        h, w = f.shape[-2:]
        cells = []
        for g in self.conf["grid_levels"]:
            for i in range(g):
                for j in range(g):
                    # Integer cell bounds from the (symbolic) size, as the numpy reference splits.
                    cells.append(self._pool(f[:, :, i * h // g : (i + 1) * h // g, j * w // g : (j + 1) * w // g]))
        return {"descriptor": l2n(torch.cat(cells, dim=1))}


def build(name: str = DEFAULT_NAME, weights: str | Path | None = None) -> XFeatRetrieval:
    if name not in VARIANTS:
        raise ValueError(f"unknown XFeat retrieval variant {name!r}; expected one of {sorted(VARIANTS)}")
    return XFeatRetrieval(VARIANTS[name], weights).eval()


def _spec(name: str):
    return retrieval_spec(
        name,
        lambda conf, weights: XFeatRetrieval(conf, weights),
        {**default_conf, **VARIANTS[name]},
        f"global descriptor: XFeat dense features, {VARIANTS[name]['pooling']} pooling over grids "
        f"{VARIANTS[name]['grid_levels']} (shipped weights, no training)",
        shipped_weights=shipped_weights,
        extra={"default": name == DEFAULT_NAME},
    )


SPEC = _spec("xfeat_gem_pyr")
GEM_SPEC = _spec("xfeat_gem")
MEAN_PYR_SPEC = _spec("xfeat_mean_pyr")
