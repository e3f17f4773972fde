"""ONNX export of the dense matchers (RoMa, tiny RoMa) under the `dense_matcher` graph contract, and their
registry entries (`TINY_ROMA_SPEC`, `ROMA_SPEC` for `imloc export`).

`query [1,3,H,W]`, `refs [B,3,H,W]` (B dynamic), RGB in [0, 1] -> `warp [B,H,W,4]`, `certainty [B,H,W]`,
`warp_rev [B,H,W,4]`, `certainty_rev [B,H,W]` (see docs/COMPONENTS.md, "RoMa export").
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from imloc.core.errors import ModelError
from imloc.export.padding import misaligned_convs, pad_conv_channels
from imloc.export.spec import IO, ExportSpec
from torch import nn

OUTPUT_NAMES = ["warp", "certainty", "warp_rev", "certainty_rev"]
OPSET = 17  # GridSample needs >= 16
DYNAMIC_AXES = {"refs": {0: "B"}, **{k: {0: "B"} for k in OUTPUT_NAMES}}


class DenseMatcherGraph(nn.Module):
    """Positional-in, tuple-out adapter for tracing a dict-in/dict-out matcher."""

    def __init__(self, matcher: nn.Module):
        super().__init__()
        self.matcher = matcher

    def forward(self, query: torch.Tensor, refs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.matcher({"query": query, "refs": refs})
        return tuple(out[k] for k in OUTPUT_NAMES)


def example_inputs(conf: dict, resolution: tuple[int, int], num_refs: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    h, w = resolution
    return torch.rand(1, 3, h, w), torch.rand(num_refs, 3, h, w)


def export_dense_matcher(matcher: nn.Module, path: str | Path, height: int, width: int, pad: bool = True) -> int:
    """Trace `matcher` at a fixed input size into `path` (opset 17), zero-pad conv channels to multiples of 8
    with the export stage's ONNX pass. Returns the number of padded convs. (`imloc export` does the same
    through the registry; this direct path serves tests and benchmarks.)"""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    graph = DenseMatcherGraph(matcher).eval()  # the exporter restores the wrapper's mode afterwards
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            graph, example_inputs({}, (height, width)), str(path),
            input_names=["query", "refs"], output_names=OUTPUT_NAMES, dynamic_axes=DYNAMIC_AXES,
            opset_version=OPSET, dynamo=False, do_constant_folding=True,
        )
    matcher.eval()
    if not pad:
        return 0
    model, changed = pad_conv_channels(onnx.load(str(path)))
    onnx.save(model, str(path))
    return changed


def run_ort(session, query: np.ndarray, refs: np.ndarray) -> dict[str, np.ndarray]:
    """Outputs of a dense-matcher `session` (`imloc.runtime.sessions.create_session`) by name."""
    outs = session.run(OUTPUT_NAMES, {"query": query.astype(np.float32), "refs": refs.astype(np.float32)})
    return dict(zip(OUTPUT_NAMES, outs))


def conv_channel_report(path: str | Path, multiple: int = 8) -> list[str]:
    """Conv nodes whose channel counts are not multiples of `multiple` ([] = every conv aligned)."""
    return [f"{n}: out {o}, in {i}" for n, o, i in misaligned_convs(onnx.load(str(path)), multiple)]


def float64_report(path: str | Path) -> list[str]:
    """Initializers, constants and casts of type float64 (ONNX Runtime lacks float64 kernels for most ops)."""
    double = onnx.TensorProto.DOUBLE
    model = onnx.load(str(path), load_external_data=False)
    bad = [f"initializer {t.name}" for t in model.graph.initializer if t.data_type == double]
    for node in model.graph.node:
        for a in node.attribute:
            if (a.name == "value" and a.t.data_type == double) or (a.name == "to" and a.i == double):
                bad.append(f"{node.op_type} {node.name}")
    return bad


# --- registry entries -------------------------------------------------------------------------------------

_IO_IN = [
    IO("query", [1, 3, "H", "W"], "float32", "query RGB in [0, 1] (normalisation is inside the graph)"),
    IO("refs", ["B", 3, "H", "W"], "float32", "B map images, RGB in [0, 1]"),
]
_IO_OUT = [
    IO("warp", ["B", "H", "W", 4], "float32", "query xy, ref xy in [-1, 1] (RoMa's convention), on the query grid"),
    IO("certainty", ["B", "H", "W"], "float32", "match probability (after sigmoid), query->ref"),
    IO("warp_rev", ["B", "H", "W", 4], "float32", "query xy, ref xy in [-1, 1], on the ref grid (ref->query)"),
    IO("certainty_rev", ["B", "H", "W"], "float32", "match probability, ref->query"),
]


def _build_tiny(conf: dict, weights: str | None) -> nn.Module:
    from imloc.export.models.tiny_roma import build_tiny_roma, load_tiny_roma

    model = load_tiny_roma(weights, conf) if weights else build_tiny_roma(conf)
    return DenseMatcherGraph(model).eval()


def dinov2_checkpoint_path(conf: dict, weights: str | Path) -> Path:
    """The DINOv2 checkpoint for RoMa: the config's `dinov2_weights`, else the official file name
    (`dinov2_vitl14_pretrain.pth`) next to the RoMa checkpoint. `imloc export roma --weights roma_outdoor.pth`
    has no second weights flag, and romatch's hub cache keeps both files in one folder."""
    if conf.get("dinov2_weights"):
        return Path(conf["dinov2_weights"])
    sibling = Path(weights).with_name(f"dinov2_{conf['dinov2']['arch']}_pretrain.pth")
    if not sibling.is_file():
        raise ModelError(f"RoMa needs the DINOv2 checkpoint: put {sibling.name} next to {Path(weights).name} "
                         f"(looked for {sibling}) or set the config key dinov2_weights")
    return sibling


def _build_roma(conf: dict, weights: str | None) -> nn.Module:
    from imloc.export.models.roma import load_roma

    if not weights:
        raise ModelError("RoMa needs --weights roma_outdoor.pth (or roma_indoor.pth: same architecture)")
    conf = dict(conf)
    dinov2 = dinov2_checkpoint_path(conf, weights)
    del conf["dinov2_weights"]
    return DenseMatcherGraph(load_roma(weights, dinov2, conf)).eval()


def _roma_default_conf() -> dict:
    from imloc.export.models.roma import RoMa

    return {**RoMa.default_conf, "dinov2_weights": None}


TINY_ROMA_SPEC = ExportSpec(
    name="tiny_roma",
    kind="dense_matcher",
    build=_build_tiny,
    default_conf={"exact_softmax": False},
    example_inputs=example_inputs,
    inputs=_IO_IN,
    outputs=_IO_OUT,
    dynamic_axes=DYNAMIC_AXES,
    default_resolution=(560, 560),
    description="tiny RoMa v1 dense matcher, bidirectional, query features once (tiny_roma_v1_outdoor.pth)",
    extra={"bidirectional": True, "output_resolution": "input", "internal_multiple": 32},
)

ROMA_SPEC = ExportSpec(
    name="roma",
    kind="dense_matcher",
    build=_build_roma,
    default_conf=_roma_default_conf(),
    example_inputs=example_inputs,
    inputs=_IO_IN,
    outputs=_IO_OUT,
    dynamic_axes=DYNAMIC_AXES,
    default_resolution=(864, 864),  # = upsample_res: the graph input; the coarse pass resizes to coarse_res
    description="RoMa dense matcher (coarse GP + refiners + upsampling), bidirectional (roma_outdoor/indoor.pth)",
    extra={"bidirectional": True, "output_resolution": "input"},
)
