"""Retrieval networks -> ONNX (`retrieval` graph contract) plus their manifest entry.

Graph: `image` float32 [1, 3, H, W] RGB in [0, 1] -> `descriptor` float32 [1, D], L2-normalised.
H and W are symbolic unless the model's resize policy is "fixed" (then the graph is exported at that size).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from imloc.export.manifest import sha256_file, update_manifest
from torch import nn

ONNX_OPSET = 17


class _ImageToDescriptor(nn.Module):
    """Positional-tensor wrapper around a dict-in/dict-out retrieval model, for the exporter."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.model({"image": image})["descriptor"]


def example_size(policy: dict) -> tuple[int, int]:
    """(width, height) the policy gives a 640x480 image: the size the graph is traced at."""
    from imloc.runtime.retrieval import policy_size  # the runtime's rule, so export and runtime agree

    return policy_size(policy, 640, 480)


def export_retrieval(
    model: nn.Module,
    path: str | os.PathLike,
    policy: dict,
    descriptor_dim: int,
    config: dict | None = None,
    weights: str | os.PathLike | None = None,
) -> dict:
    """Export `model` (dict-in/dict-out: {"image"} -> {"descriptor"}) to `path`; returns its manifest entry."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    w, h = example_size(policy)
    fixed = policy["mode"] == "fixed"
    wrapper = _ImageToDescriptor(model.eval()).eval()
    example = torch.rand(1, 3, h, w)
    with torch.no_grad():
        wrapper(example)  # eager warm-up: fills caches (e.g. interpolated position embeddings) before tracing
        torch.onnx.export(
            wrapper,
            (example,),
            str(path),
            input_names=["image"],
            output_names=["descriptor"],
            dynamic_axes=None if fixed else {"image": {2: "H", 3: "W"}},
            opset_version=ONNX_OPSET,
            dynamo=False,
        )
    from importlib.metadata import version

    shape = [1, 3, h, w] if fixed else [1, 3, "H", "W"]
    return {
        "kind": "retrieval",
        "file": path.name,
        "opset": ONNX_OPSET,
        "inputs": [{"name": "image", "shape": shape, "dtype": "float32", "meaning": "RGB in [0, 1]"}],
        "outputs": [{"name": "descriptor", "shape": [1, int(descriptor_dim)], "dtype": "float32",
                     "meaning": "L2-normalised global descriptor"}],
        "resolution": [h, w],
        "config": {"descriptor_dim": int(descriptor_dim), "resize": dict(policy), **(config or {})},
        "sha256": sha256_file(path),
        "weights_sha256": sha256_file(weights) if weights else None,
        "package_version": version("imloc-edge"),
    }


def export_default_retrieval(models_dir: str | os.PathLike, names: list[str] | None = None) -> list[str]:
    """Export the XFeat-pooling retrieval variants (shipped weights) into a models folder."""
    from imloc.export.models import default_retrieval as dr
    from imloc.export.models.xfeat import shipped_weights

    names = names or [dr.DEFAULT_NAME]
    for name in names:
        model = dr.build(name)
        entry = export_retrieval(model, Path(models_dir) / f"{name}.onnx", model.conf["resize"], model.descriptor_dim,
                                 config={"default": name == dr.DEFAULT_NAME, "variant": dr.VARIANTS[name]},
                                 weights=shipped_weights())
        update_manifest(models_dir, {name: entry})
    return names
