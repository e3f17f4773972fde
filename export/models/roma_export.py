"""ONNX export of the dense matchers (RoMa, tiny RoMa) under the `dense_matcher` graph contract.

`query [1,3,H,W]`, `refs [B,3,H,W]` (B dynamic), RGB in [0, 1] -> `warp [B,H',W',4]`, `certainty [B,H',W']`,
`warp_rev [B,H',W',4]`, `certainty_rev [B,H',W']` (see docs/ARCHITECTURE.md, "RoMa export").
"""

from __future__ import annotations

import copy
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from imloc.export.models.roma_padding import pad_conv_channels
from imloc.maps.errors import ModelError
from torch import nn

OUTPUT_NAMES = ["warp", "certainty", "warp_rev", "certainty_rev"]
OPSET = 17  # GridSample needs >= 16


class DenseMatcherGraph(nn.Module):
    """Positional-in, tuple-out adapter for tracing a dict-in/dict-out matcher."""

    def __init__(self, matcher: nn.Module):
        super().__init__()
        self.matcher = matcher

    def forward(self, query: torch.Tensor, refs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.matcher({"query": query, "refs": refs})
        return tuple(out[k] for k in OUTPUT_NAMES)


def export_dense_matcher(
    matcher: nn.Module, path: str | Path, height: int, width: int, example_refs: int = 2, pad_multiple: int = 8
) -> dict:
    """Trace `matcher` at a fixed input size and write an ONNX graph. Returns the graph's io description
    (manifest `inputs`/`outputs`). pad_multiple: zero-pad conv channels to multiples of it (0: off);
    the padding is applied to a copy, `matcher` itself is left as it is."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if pad_multiple:
        matcher = copy.deepcopy(matcher)
        pad_conv_channels(matcher, pad_multiple)
    graph = DenseMatcherGraph(matcher).eval()  # the exporter restores the wrapper's mode afterwards
    query = torch.rand(1, 3, height, width)
    refs = torch.rand(example_refs, 3, height, width)
    with torch.no_grad():
        eager = graph(query, refs)  # fills the constant caches (grids, position embedding) outside the trace
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", category=torch.jit.TracerWarning)
            torch.onnx.export(
                graph,
                (query, refs),
                str(path),
                input_names=["query", "refs"],
                output_names=OUTPUT_NAMES,
                dynamic_axes={"refs": {0: "B"}, **{k: {0: "B"} for k in OUTPUT_NAMES}},
                opset_version=OPSET,
                dynamo=False,
                do_constant_folding=True,
            )
    out_h, out_w = eager[1].shape[-2:]
    return {
        "inputs": [
            {"name": "query", "shape": [1, 3, height, width], "dtype": "float32", "meaning": "query RGB in [0, 1]"},
            {"name": "refs", "shape": ["B", 3, height, width], "dtype": "float32", "meaning": "map images, RGB [0, 1]"},
        ],
        "outputs": [
            {"name": "warp", "shape": ["B", out_h, out_w, 4], "dtype": "float32",
             "meaning": "query xy, ref xy in [-1, 1] (RoMa convention), on the query's grid"},
            {"name": "certainty", "shape": ["B", out_h, out_w], "dtype": "float32", "meaning": "match probability"},
            {"name": "warp_rev", "shape": ["B", out_h, out_w, 4], "dtype": "float32",
             "meaning": "query xy, ref xy in [-1, 1], on the ref's grid"},
            {"name": "certainty_rev", "shape": ["B", out_h, out_w], "dtype": "float32",
             "meaning": "match probability, ref->query"},
        ],
    }


def ort_session(path: str | Path, threads: int = 0):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # ORT raises its own exception types
        raise ModelError(f"ONNX Runtime cannot load {path}: {e}") from None


def run_ort(session, query: np.ndarray, refs: np.ndarray) -> dict[str, np.ndarray]:
    outs = session.run(OUTPUT_NAMES, {"query": query.astype(np.float32), "refs": refs.astype(np.float32)})
    return dict(zip(OUTPUT_NAMES, outs))


def _conv_weights(model) -> dict[str, list[int]]:
    dims = {t.name: list(t.dims) for t in model.graph.initializer}
    for node in model.graph.node:  # constant folding may leave weights as Constant nodes
        if node.op_type == "Constant":
            for a in node.attribute:
                if a.name == "value":
                    dims[node.output[0]] = list(a.t.dims)
    return dims


def conv_channel_report(path: str | Path, multiple: int = 8, allow_image_input: bool = False) -> list[str]:
    """Conv nodes whose input or output channel count is not a multiple of `multiple` (empty list = all padded).
    allow_image_input: accept input channel counts of 1 and 3 (convs reading the image itself)."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    weights = _conv_weights(model)
    bad = []
    for node in model.graph.node:
        if node.op_type != "Conv":
            continue
        if node.input[1] not in weights:
            bad.append(f"{node.name}: weight {node.input[1]} is not a constant")
            continue
        dims = weights[node.input[1]]  # [out, in/groups, kh, kw]
        group = next((a.i for a in node.attribute if a.name == "group"), 1)
        c_out, c_in = dims[0], dims[1] * group
        in_ok = c_in % multiple == 0 or (allow_image_input and c_in in (1, 3))
        if c_out % multiple or not in_ok:
            bad.append(f"{node.name}: in {c_in}, out {c_out}, group {group}")
    return bad


def float64_report(path: str | Path) -> list[str]:
    """Initializers, constants and casts of type float64 (ONNX Runtime lacks float64 kernels for most ops)."""
    import onnx

    double = onnx.TensorProto.DOUBLE
    model = onnx.load(str(path), load_external_data=False)
    bad = [f"initializer {t.name}" for t in model.graph.initializer if t.data_type == double]
    for node in model.graph.node:
        for a in node.attribute:
            if (a.name == "value" and a.t.data_type == double) or (a.name == "to" and a.i == double):
                bad.append(f"{node.op_type} {node.name}")
    return bad


def time_torch_vs_ort(
    matcher: nn.Module, onnx_path: str | Path, height: int, width: int, num_refs: int = 1, repeats: int = 3
) -> dict:
    """Median wall time of torch (eager, no grad) and ONNX Runtime (CPU) on the same random input."""
    query = torch.rand(1, 3, height, width)
    refs = torch.rand(num_refs, 3, height, width)
    session = ort_session(onnx_path)
    times: dict[str, list[float]] = {"torch": [], "ort": []}
    with torch.no_grad():
        for _ in range(repeats + 1):  # first run of each is warm-up
            t0 = time.perf_counter()
            ref = matcher({"query": query, "refs": refs})
            times["torch"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            got = run_ort(session, query.numpy(), refs.numpy())
            times["ort"].append(time.perf_counter() - t0)
    t_torch, t_ort = float(np.median(times["torch"][1:])), float(np.median(times["ort"][1:]))
    return {
        "height": height, "width": width, "num_refs": num_refs, "repeats": repeats,
        "torch_s": t_torch, "ort_s": t_ort, "ort_over_torch": t_ort / t_torch,
        "max_abs_diff_warp": float(np.abs(got["warp"] - ref["warp"].numpy()).max()),
        "max_abs_diff_certainty": float(np.abs(got["certainty"] - ref["certainty"].numpy()).max()),
    }
