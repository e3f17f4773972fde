"""Common export path: build the torch module, trace it to ONNX (TorchScript exporter, opset 17),
check the graph, pad convolution channels, optionally convert to float16, and describe it for the manifest."""

from __future__ import annotations

import os
import time
from pathlib import Path

import onnx
from imloc.core.atomic import atomic_path
from imloc.core.digest import sha256_file
from imloc.core.errors import ModelError
from imloc.export.registry import get_spec
from imloc.export.tracing import OPSET, graph_shapes, provenance, to_float16, trace_to_onnx
from imloc.runtime.manifest import update_manifest


def export_model(
    name: str,
    out_dir: str | os.PathLike,
    conf: dict | None = None,
    weights: str | os.PathLike | None = None,
    resolution: tuple[int, int] | None = None,
    fp16: bool = False,
    pad: bool = True,
    opset: int = OPSET,
    log=print,
) -> dict:
    """Export registry model `name` into `out_dir` and record it in the manifest. Returns the manifest entry.
    The entry is named `name`, or `name_fp16` for the float16 variant."""
    if opset < 17:
        raise ModelError(f"opset {opset} is too old: these graphs need >= 17 (GridSample, LayerNormalization)")
    spec = get_spec(name)
    unknown = set(conf or {}) - set(spec.default_conf)
    if unknown:
        raise ModelError(f"{name}: unknown config keys {sorted(unknown)}; known: {sorted(spec.default_conf)}")
    conf = {**spec.default_conf, **(conf or {})}
    resolution = tuple(resolution or spec.default_resolution)
    if weights is None:
        if spec.shipped_weights is None:
            raise ModelError(f"{name}: no weights ship with the packages; pass --weights PATH")
        weights_path = spec.shipped_weights()
    else:
        weights_path = Path(weights)
    if not Path(weights_path).is_file():
        raise ModelError(f"{name}: weights file not found: {weights_path}")

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    multi = getattr(spec, "export_graphs", None)  # several graphs + a parent entry (adaptive LightGlue)
    if multi is not None:
        return multi(spec, out_dir, conf, Path(weights_path), resolution, fp16, opset, log)
    entry_name = f"{name}_fp16" if fp16 else name
    t0 = time.perf_counter()
    log(f"[{entry_name}] building {spec.description or name}")
    module = spec.build(conf, str(weights_path))
    inputs = spec.example_inputs(conf, resolution)

    final = out_dir / f"{entry_name}.onnx"
    with atomic_path(final, suffix=".onnx") as tmp:
        log(f"[{entry_name}] tracing at {resolution[0]}x{resolution[1]}, opset {opset}")
        trace_to_onnx(module, inputs, spec, tmp, opset)
        model = onnx.load(str(tmp))
        onnx.checker.check_model(model)
        padded_convs = 0
        if pad:
            from imloc.export.padding import pad_conv_channels

            model, padded_convs = pad_conv_channels(model)
            log(f"[{entry_name}] padded {padded_convs} convolutions to channel multiples of 8")
        if fp16:
            model = to_float16(model)
        onnx.checker.check_model(model)
        onnx.save(model, str(tmp))

    entry = {
        "kind": spec.kind,
        "file": final.name,
        "opset": opset,
        "inputs": spec.io_dicts("inputs", conf, graph_shapes(model)),
        "outputs": spec.io_dicts("outputs", conf, graph_shapes(model)),
        "dynamic_axes": {k: {str(a): s for a, s in v.items()} for k, v in spec.dynamic_axes.items()},
        "resolution": list(resolution),
        "config": {**conf, **spec.extra, **({"pairs_with": spec.pairs_with} if spec.pairs_with else {})},
        "precision": "fp16" if fp16 else "fp32",
        "padded_convs": padded_convs,
        "sha256": sha256_file(final),
        **provenance(weights_path),
    }
    update_manifest(out_dir, {entry_name: entry})
    size_mb = final.stat().st_size / 1e6
    log(f"[{entry_name}] wrote {final} ({size_mb:.1f} MB) in {time.perf_counter() - t0:.1f} s")
    return entry
