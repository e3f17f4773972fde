"""The graph steps every export shares (one-graph models in `onnx_export`, multi-graph ones like the adaptive
LightGlue in their own module): trace to ONNX (TorchScript exporter, opset 17), read a graph's IO shapes, convert
to float16, and the package version the manifest records."""

from __future__ import annotations

import warnings
from pathlib import Path

import onnx
import torch
from imloc.core.digest import sha256_file
from imloc.core.errors import ModelError
from imloc.core.version import package_version
from imloc.export.spec import ExportSpec

OPSET = 17


def provenance(weights_path: str | Path) -> dict:
    """What a manifest entry records about where its graph came from: the weights file and the package versions."""
    return {"weights": Path(weights_path).name, "weights_sha256": sha256_file(weights_path),
            "package_version": package_version(),
            "exported_with": {"torch": torch.__version__, "onnx": onnx.__version__}}


def trace_to_onnx(module: torch.nn.Module, inputs: tuple, spec: ExportSpec, path: Path, opset: int = OPSET) -> None:
    """torch.onnx.export with the spec's names and dynamic axes; exporter chatter silenced."""
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            inputs,
            str(path),
            input_names=[io.name for io in spec.inputs],
            output_names=[io.name for io in spec.outputs],
            dynamic_axes=spec.dynamic_axes,
            opset_version=opset,
            do_constant_folding=True,
            dynamo=False,
        )


def graph_shapes(model: onnx.ModelProto) -> dict[str, list]:
    """name -> shape of every graph input/output: ints where the graph fixes them, else the symbol."""
    shapes = {}
    for value in list(model.graph.input) + list(model.graph.output):
        dims = value.type.tensor_type.shape.dim
        shapes[value.name] = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in dims]
    return shapes


def topological_sort(graph: onnx.GraphProto) -> None:
    """Reorder nodes so each one follows the producers of its inputs (the fp16 converter appends its casts)."""
    available = {i.name for i in graph.input} | {t.name for t in graph.initializer} | {""}
    pending = list(graph.node)
    ordered = []
    while pending:
        remaining = []
        for node in pending:
            if all(i in available for i in node.input):
                ordered.append(node)
                available.update(node.output)
            else:
                remaining.append(node)
        if len(remaining) == len(pending):
            raise ModelError(f"graph has a cycle or a dangling input near node {remaining[0].name!r}")
        pending = remaining
    del graph.node[:]
    graph.node.extend(ordered)


def to_float16(model: onnx.ModelProto) -> onnx.ModelProto:
    """Weights and compute in float16, graph inputs and outputs kept float32 (so the runtime's contract
    does not change). Uses onnxruntime's converter (the onnxconverter-common code)."""
    from onnxruntime.transformers.float16 import convert_float_to_float16

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # TopK/GridSample/ArgMax-heavy post-processing stays float32: fp16 there changes which keypoints win.
        model = convert_float_to_float16(
            model, keep_io_types=True, op_block_list=["TopK", "GridSample", "ArgMax", "ReduceMax", "Range"]
        )
    topological_sort(model.graph)
    return model
