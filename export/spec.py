"""What an exporter declares: how to build the torch module, example inputs for tracing, the graph's
input/output contract for the manifest, and which axes stay dynamic."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch


@dataclass(frozen=True)
class IO:
    name: str
    shape: list  # ints, or strings for symbolic sizes ("H", "K0"); "{key}" is filled from the config
    dtype: str
    meaning: str


@dataclass(frozen=True)
class ExportSpec:
    name: str
    kind: str  # extractor | matcher | dense_matcher | retrieval (docs/ARCHITECTURE.md "Model contracts")
    build: Callable[[dict, str | None], torch.nn.Module]  # (config, weights path or None) -> eval module
    default_conf: dict
    example_inputs: Callable[[dict, tuple[int, int]], tuple[torch.Tensor, ...]]  # (config, (H, W))
    inputs: list[IO]
    outputs: list[IO]
    dynamic_axes: dict[str, dict[int, str]]
    shipped_weights: Callable[[], Path] | None = None  # None: no weights ship with the packages
    default_resolution: tuple[int, int] = (480, 640)  # (H, W) used for tracing and parity
    pairs_with: str | None = None
    description: str = ""
    extra: dict = field(default_factory=dict)  # copied into the manifest config

    def io_dicts(self, which: str, conf: dict, graph_shapes: dict[str, list] | None = None) -> list[dict]:
        """Manifest IO entries. Sizes the exported graph fixes (`graph_shapes`: name -> ints or symbols)
        win over the declared ones; "{key}" placeholders are filled from the config."""
        items = self.inputs if which == "inputs" else self.outputs
        out = []
        for io in items:
            shape = [conf.get(s[1:-1], s) if isinstance(s, str) and s.startswith("{") else s for s in io.shape]
            actual = (graph_shapes or {}).get(io.name)
            if actual is not None and len(actual) == len(shape):
                shape = [a if isinstance(a, int) else d for a, d in zip(actual, shape)]
            out.append({"name": io.name, "shape": shape, "dtype": io.dtype, "meaning": io.meaning})
        return out


def image_example_inputs(conf: dict, resolution: tuple[int, int]) -> tuple[torch.Tensor, ...]:
    """Tracing input of a one-image graph: a random RGB image of `resolution` (h, w) in [0, 1]."""
    return (torch.rand(1, 3, *resolution),)


def sparse_extractor_contract(size_multiple: int, keypoints: str, scores: str) -> dict:
    """The `ExportSpec` fields every sparse extractor graph shares (xfeat, disk): image [1,3,H,W] (H, W dynamic,
    multiples of `size_multiple`) -> keypoints [1,K,2], scores [1,K], descriptors [1,K,D] (K, D from the config);
    `keypoints` and `scores` say what those outputs hold for this extractor."""
    return dict(
        kind="extractor",
        example_inputs=image_example_inputs,
        inputs=[IO("image", [1, 3, "H", "W"], "float32", f"RGB in [0, 1]; H and W multiples of {size_multiple}")],
        outputs=[
            IO("keypoints", [1, "{num_keypoints}", 2], "float32", keypoints),
            IO("scores", [1, "{num_keypoints}"], "float32", scores),
            IO("descriptors", [1, "{num_keypoints}", "{descriptor_dim}"], "float32", "L2-normalised descriptors"),
        ],
        dynamic_axes={"image": {2: "H", 3: "W"}},
    )
