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


class ImageToDescriptor(nn.Module):
    """Positional wrapper for the exporter: `image` [1, 3, H, W] -> `descriptor` [1, D]."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        self.descriptor_dim = model.descriptor_dim

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.model({"image": image})["descriptor"]


def policy_example_size(policy: dict, width: int = 640, height: int = 480) -> tuple[int, int]:
    """(height, width) the runtime feeds a `width x height` image under `policy` (the runtime's own rule)."""
    from imloc.runtime.retrieval import policy_size

    w, h = policy_size(policy, width, height)
    return h, w


def retrieval_spec(name: str, build_model, default_conf: dict, description: str, shipped_weights=None,
                   extra: dict | None = None):
    """The registry entry (`imloc.export.spec.ExportSpec`) of a retrieval network.

    `build_model(conf, weights) -> module` with a `descriptor_dim`; the checkpoint decides the descriptor size, so
    the build writes it back into `conf` (the manifest's IO shapes and config are made from that dict).
    A "fixed" resize policy gives a graph of that exact size whatever `--resolution` says."""
    from imloc.export.spec import IO, ExportSpec

    def build(conf: dict, weights: str | None) -> nn.Module:
        model = build_model(conf, weights).eval()
        conf["descriptor_dim"] = int(model.descriptor_dim)
        return ImageToDescriptor(model).eval()

    def example_inputs(conf: dict, resolution: tuple[int, int]) -> tuple[torch.Tensor, ...]:
        h, w = policy_example_size(conf["resize"], 640, 480) if conf["resize"]["mode"] == "fixed" else resolution
        return (torch.rand(1, 3, h, w),)

    fixed = default_conf["resize"]["mode"] == "fixed"
    return ExportSpec(
        name=name,
        kind="retrieval",
        build=build,
        default_conf=default_conf,
        example_inputs=example_inputs,
        inputs=[IO("image", [1, 3, "H", "W"], "float32",
                   "RGB in [0, 1], sized by config.resize (one fixed size when its mode is 'fixed')")],
        outputs=[IO("descriptor", [1, "{descriptor_dim}"], "float32", "L2-normalised global descriptor")],
        dynamic_axes={} if fixed else {"image": {2: "H", 3: "W"}},
        shipped_weights=shipped_weights,
        default_resolution=policy_example_size(default_conf["resize"]),
        description=description,
        extra=dict(extra or {}),
    )
