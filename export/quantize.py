"""Static int8 quantization of exported graphs with ONNX Runtime's tooling (`onnxruntime.quantization`).

`quantize_model(models_dir, name, images)` reads the fp32 entry `name` of a models folder, calibrates activation
ranges on map images (read by the caller: `imloc export --int8 --calibration` takes a map or a dataset) fed at the
size the runtime feeds them (extractor: the working size of `SparseMatcher`;
retrieval: the model's resize policy), writes `{name}_int8.onnx` and records it in the manifest as entry
`{name}_int8` with `precision: "int8"`, `base: name` and the quantization settings (format, per-channel,
calibration source and image count, which convolutions stayed fp32). The runtime picks it by that record
(`Localizer` config `precision`).

Which convolutions are quantized: MLAS' int8 convolution loses to the fp32 NCHWc kernels on layers with few input
channels (XFeat block1 at full resolution, RESULTS "Figures from comments"), so convolutions with fewer than
`min_channels` input channels stay fp32; XFeat's detection heads stay fp32 because their logits decide which
keypoints win.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import onnx
from imloc.core.atomic import atomic_path
from imloc.core.config import merge_conf
from imloc.core.digest import sha256_file
from imloc.core.errors import InputError, ModelError
from imloc.runtime.manifest import read_manifest, update_manifest
from imloc.runtime.models import is_multi_graph

default_conf = {
    "format": "qdq",  # qdq | qoperator: QuantizeLinear/DequantizeLinear pairs, or QLinearConv operators
    "per_channel": True,  # one weight scale per output channel (per-tensor costs XFeat descriptors accuracy)
    "method": "minmax",  # minmax | percentile | entropy (calibration of activation ranges)
    "min_channels": 16,  # convolutions with fewer input channels stay fp32 (slower in int8 on MLAS, see above)
    "exclude": None,  # node-name substrings kept fp32; None: the model's entry of EXCLUDE
    "max_images": 32,  # calibration images (evenly spread over the source)
    "reduce_range": False,  # 7-bit weights: for CPUs whose u8s8 kernels saturate (AVX2 vpmaddubsw); off measured fine
}

# Per model, nodes kept fp32 for accuracy: XFeat's keypoint and heatmap heads (their logits pick the keypoints).
EXCLUDE = {"xfeat": ["heatmap_head", "keypoint_head"]}
INT8_SUFFIX = "_int8"


def int8_name(name: str) -> str:
    return f"{name}{INT8_SUFFIX}"


class ImageCalibration:
    """`onnxruntime.quantization.CalibrationDataReader` over uint8 RGB images: yields `{"image": [1, 3, H, W]}`
    at the size `size_of(width, height) -> (w, h)` gives for each image's original size."""

    def __init__(self, images: list[tuple[np.ndarray, tuple[int, int]]], size_of: Callable, input_name: str = "image"):
        self.images, self.size_of, self.input_name = images, size_of, input_name
        self._it: Iterator | None = None

    def get_next(self) -> dict | None:
        from imloc.runtime.images import resize_image, to_tensor

        if self._it is None:
            self._it = iter(self.images)
        item = next(self._it, None)
        if item is None:
            return None
        rgb, (w, h) = item
        return {self.input_name: to_tensor(resize_image(rgb, *self.size_of(w, h)))}

    def rewind(self) -> None:
        self._it = None


def input_size_fn(entry: dict) -> Callable[[int, int], tuple[int, int]]:
    """(w, h) -> the size the runtime feeds this model for an image of that original size."""
    config = entry.get("config", {})
    if entry["kind"] == "retrieval":
        from imloc.runtime.retrieval import policy_size

        return lambda w, h: policy_size(config["resize"], w, h)
    if entry["kind"] == "extractor":
        from imloc.runtime.matching import working_size

        multiple = int(config.get("size_multiple", 32))
        return lambda w, h: working_size(w, h, max(w, h), multiple)
    raise ModelError(f"int8 quantization covers extractors and retrieval models, not {entry['kind']!r} models")


def nodes_kept_fp32(model: onnx.ModelProto, min_channels: int, exclude: list[str]) -> list[str]:
    """Names of the Conv nodes that stay fp32: input channels (weight dim 1 x group) < min_channels, or a name
    containing one of `exclude`."""
    weights = {t.name: list(t.dims) for t in model.graph.initializer}
    kept = []
    for node in model.graph.node:
        if node.op_type != "Conv":
            continue
        dims = weights.get(node.input[1]) if len(node.input) > 1 else None
        group = next((a.i for a in node.attribute if a.name == "group"), 1)
        narrow = dims is not None and len(dims) > 1 and dims[1] * group < min_channels
        if narrow or any(s in node.name for s in exclude):
            kept.append(node.name)
    return kept


@contextmanager
def _quiet_quantizer():
    """The quantizer logs a pre-processing hint on the root logger for every call: noise for users."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)


def quantize_model(models_dir: str | os.PathLike, name: str, images: list[tuple[np.ndarray, tuple[int, int]]],
                   conf: dict | None = None, source: str = "", log=print) -> dict:
    """Quantize the fp32 entry `name` of `models_dir` to int8 (static, calibrated on `images`) and record it as
    `{name}_int8`. Returns the manifest entry. `source`: what the calibration images are (recorded)."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    conf = merge_conf(default_conf, conf, "quantize", name="int8 quantization")
    if conf["format"] not in ("qdq", "qoperator"):
        raise InputError(f"quantization format must be qdq or qoperator, not {conf['format']!r}")
    methods = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
               "entropy": CalibrationMethod.Entropy}
    if conf["method"] not in methods:
        raise InputError(f"calibration method must be one of {', '.join(methods)}, not {conf['method']!r}")
    models_dir = Path(models_dir)
    manifest = read_manifest(models_dir)
    entry = manifest["models"].get(name)
    if entry is None:
        raise ModelError(f"models folder {models_dir} has no model {name!r} to quantize (export it first)")
    if entry.get("precision", "fp32") != "fp32":
        raise ModelError(f"model {name!r} is {entry['precision']}; int8 quantization starts from an fp32 graph")
    if is_multi_graph(entry):
        raise ModelError(f"model {name!r} is a multi-graph matcher; int8 covers extractors and retrieval models")
    size_of = input_size_fn(entry)
    src = models_dir / entry["file"]
    model = onnx.load(str(src))
    exclude = EXCLUDE.get(name, []) if conf["exclude"] is None else list(conf["exclude"])
    kept = nodes_kept_fp32(model, int(conf["min_channels"]), exclude)
    n_conv = sum(n.op_type == "Conv" for n in model.graph.node)
    input_name = entry["inputs"][0]["name"]
    out_name = int8_name(name)
    final = models_dir / f"{out_name}.onnx"
    t0 = time.perf_counter()
    log(f"[{out_name}] calibrating on {len(images)} images ({conf['method']}), {conf['format']}, "
        f"{'per-channel' if conf['per_channel'] else 'per-tensor'}; {len(kept)}/{n_conv} convolutions stay fp32")
    with atomic_path(final, suffix=".onnx") as tmp, _quiet_quantizer():
        quantize_static(
            str(src), str(tmp), ImageCalibration(images, size_of, input_name),
            quant_format=QuantFormat.QDQ if conf["format"] == "qdq" else QuantFormat.QOperator,
            per_channel=bool(conf["per_channel"]), reduce_range=bool(conf["reduce_range"]),
            op_types_to_quantize=["Conv"], nodes_to_exclude=kept,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, calibrate_method=methods[conf["method"]],
        )
        onnx.checker.check_model(str(tmp))
    record = {
        **{k: v for k, v in entry.items() if k not in ("sha256", "file", "precision")},
        "file": final.name,
        "precision": "int8",
        "base": name,
        "base_sha256": entry["sha256"],
        "quantization": {
            "tool": "onnxruntime.quantization.quantize_static",
            "format": conf["format"], "per_channel": bool(conf["per_channel"]), "method": conf["method"],
            "reduce_range": bool(conf["reduce_range"]), "activations": "uint8", "weights": "int8",
            "calibration": {"source": str(source), "images": len(images)},
            "quantized_convs": n_conv - len(kept), "fp32_convs": kept,
        },
        "sha256": sha256_file(final),
    }
    update_manifest(models_dir, {out_name: record})
    log(f"[{out_name}] wrote {final} ({final.stat().st_size / 1e6:.2f} MB, fp32 {src.stat().st_size / 1e6:.2f} MB) "
        f"in {time.perf_counter() - t0:.1f} s")
    return record
