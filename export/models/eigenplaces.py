"""EigenPlaces (Berton et al., ICCV 2023): ResNet trunk + L2Norm, GeM, Linear, L2Norm.

Loads the official torch-hub checkpoints (`{backbone}_{dim}_eigenplaces.pth`, a plain state dict) whose keys
follow `GeoLocalizationNet_`: `backbone.{0..7}.*` (torchvision ResNet children without avgpool/fc) and
`aggregation.1.p` (GeM), `aggregation.3.weight|bias` (the FC). ImageNet normalisation is inside the graph.
"""

from __future__ import annotations

from pathlib import Path

import torch
from imloc.core.errors import ModelError
from imloc.export.models.dinov2 import load_checked, read_checkpoint
from imloc.export.models.resnet import build_resnet_trunk
from imloc.export.models.retrieval_common import GeM, ImageNetNorm, l2n, resize_policy, retrieval_spec
from torch import nn

default_conf = {
    "backbone": "ResNet50",
    "descriptor_dim": 2048,
    "resize": resize_policy("longest_side", 512),
}
BACKBONE_DEPTHS = {"ResNet50": 50, "ResNet101": 101}


class L2Norm(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return l2n(x)


class Flatten(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(1)


class EigenPlaces(nn.Module):
    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = conf = {**default_conf, **(conf or {})}
        if conf["backbone"] not in BACKBONE_DEPTHS:
            raise ModelError(f"EigenPlaces backbone {conf['backbone']!r} unsupported; use {sorted(BACKBONE_DEPTHS)}")
        self.normalize = ImageNetNorm()
        self.backbone = build_resnet_trunk(BACKBONE_DEPTHS[conf["backbone"]])
        # Same indices as the official Sequential, so `aggregation.1.p` / `aggregation.3.*` keys load.
        self.aggregation = nn.Sequential(L2Norm(), GeM(), Flatten(), nn.Linear(2048, conf["descriptor_dim"]), L2Norm())
        self.descriptor_dim = conf["descriptor_dim"]

    def forward(self, data: dict) -> dict:
        """data: {"image": [B, 3, H, W] RGB in [0, 1]} -> {"descriptor": [B, D] L2-normalised}"""
        return {"descriptor": self.aggregation(self.backbone(self.normalize(data["image"])))}


def load_eigenplaces(checkpoint: str | Path | dict[str, torch.Tensor], backbone: str = "ResNet50") -> EigenPlaces:
    """EigenPlaces from an official checkpoint file or state dict; the descriptor size is read from the FC."""
    state = checkpoint if isinstance(checkpoint, dict) else read_checkpoint(checkpoint, "EigenPlaces")
    fc = state.get("aggregation.3.weight")
    if fc is None or fc.ndim != 2:
        raise ModelError("EigenPlaces checkpoint lacks aggregation.3.weight (the FC layer); "
                         f"its first keys: {', '.join(list(state)[:5])}")
    model = EigenPlaces({"backbone": backbone, "descriptor_dim": int(fc.shape[0])})
    return load_checked(model, state, "EigenPlaces").eval()


SPEC = retrieval_spec(
    "eigenplaces",
    lambda conf, weights: load_eigenplaces(weights, conf["backbone"]),
    default_conf,
    "EigenPlaces ResNet-50 + GeM + FC (official torch-hub checkpoint, e.g. ResNet50_2048_eigenplaces.pth)",
)
