"""ONNX Runtime sessions for the exported graphs: provider choice, thread counts, thread-safe calls.

Device "auto" takes CUDA when onnxruntime-gpu is installed and a GPU answers, else the CPU. An explicit
device ("cpu", "cuda", "tensorrt", "openvino", "coreml", "directml") must be available or it is an
error, never a silent CPU fallback. `InferenceSession.run` is safe to call from several threads at once,
so one `OnnxModel` serves every thread of a `Localizer`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import onnxruntime as ort
from imloc.core.errors import ModelError
from imloc.runtime.manifest import create_session

PROVIDERS = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
    "directml": "DmlExecutionProvider",
}

_ORT_TYPES = {"tensor(float)": np.float32, "tensor(int64)": np.int64, "tensor(int32)": np.int32,
              "tensor(float16)": np.float16, "tensor(bool)": np.bool_, "tensor(uint8)": np.uint8}


def select_providers(device: str = "auto", available: list[str] | None = None) -> list[str]:
    """Provider list for ONNX Runtime, best first, always ending with the CPU as the fallback for
    operators an accelerator lacks. Raises `ModelError` for an unknown or unavailable device."""
    available = list(ort.get_available_providers() if available is None else available)
    if device == "auto":
        return [p for p in ("CUDAExecutionProvider",) if p in available] + ["CPUExecutionProvider"]
    name = PROVIDERS.get(device, device if device.endswith("ExecutionProvider") else None)
    if name is None:
        raise ModelError(f"unknown device {device!r}; choose from auto, {', '.join(PROVIDERS)}")
    if name not in available:
        hint = " (install onnxruntime-gpu and check the CUDA driver)" if device in ("cuda", "tensorrt") else ""
        raise ModelError(f"device {device!r} needs {name}, which this onnxruntime lacks{hint}; "
                         f"available: {', '.join(available)}")
    return [name] if name == "CPUExecutionProvider" else [name, "CPUExecutionProvider"]


class OnnxModel:
    """One ONNX graph in one session. Call with keyword arrays; returns `{output name: array}`."""

    def __init__(self, path: str | os.PathLike, name: str | None = None, spec: dict | None = None,
                 device: str = "auto", threads: int = 0, inter_threads: int = 1):
        self.path = Path(path)
        self.name = name or self.path.stem
        self.spec = dict(spec or {})
        if not self.path.is_file():
            raise ModelError(f"model {self.name}: file not found: {self.path}")
        providers = select_providers(device)
        try:  # threads 0 / None: all cores
            self.session = create_session(self.path, threads or None, providers, inter_threads)
        except Exception as e:  # ORT raises its own exception types for corrupt or unsupported graphs
            raise ModelError(f"model {self.name}: ONNX Runtime cannot load {self.path}: {e}") from e
        self.providers = self.session.get_providers()
        if device not in ("auto", "cpu") and providers[0] not in self.providers:
            raise ModelError(f"model {self.name}: {providers[0]} was requested but the session fell back to "
                             f"{', '.join(self.providers)} (no usable device?)")
        self.inputs = {i.name: i for i in self.session.get_inputs()}
        self.output_names = [o.name for o in self.session.get_outputs()]

    @property
    def device(self) -> str:
        first = self.providers[0]
        return next((k for k, v in PROVIDERS.items() if v == first), first)

    def input_shape(self, name: str) -> list:
        """Declared shape of an input: ints for fixed axes, strings (or None) for symbolic ones."""
        return list(self.inputs[name].shape)

    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        missing = set(self.inputs) - set(inputs)
        if missing:
            raise ModelError(f"model {self.name}: missing inputs {sorted(missing)}")
        feeds = {}
        for key, value in inputs.items():
            if key not in self.inputs:
                raise ModelError(f"model {self.name}: unexpected input {key!r}; inputs: {sorted(self.inputs)}")
            dtype = _ORT_TYPES.get(self.inputs[key].type, None)
            feeds[key] = np.ascontiguousarray(value, dtype=dtype)
        outputs = self.session.run(self.output_names, feeds)  # flushes denormals (manifest.Session)
        return dict(zip(self.output_names, outputs))


def load_model(models_dir: str | os.PathLike, name: str, device: str = "auto", threads: int = 0):
    """The model `name` of a models folder, checked against its manifest (`imloc.runtime.manifest`)."""
    return open_model(models_dir, name, model_spec(models_dir, name), device=device, threads=threads)


def open_model(models_dir: str | os.PathLike, name: str, spec: dict, device: str = "auto", threads: int = 0,
               manifest: dict | None = None):
    """`OnnxModel` for a one-graph entry; `AdaptiveLightGlue` for a multi-graph matcher (its entry's
    `config.parts`), which takes the same call. `manifest`: the folder's manifest, if already read and verified."""
    if "parts" in spec.get("config", {}):
        from imloc.runtime.lightglue_adaptive import AdaptiveLightGlue

        return AdaptiveLightGlue(models_dir, name, device=device, threads=threads, manifest=manifest)
    return OnnxModel(Path(models_dir) / spec["file"], name=name, spec=spec, device=device, threads=threads)


def model_spec(models_dir: str | os.PathLike, name: str) -> dict:
    """Manifest entry of `name` (kind, file, inputs, outputs, resolution, config...)."""
    manifest = read_manifest(models_dir)
    models = manifest["models"]
    if name not in models:
        raise ModelError(f"models folder {models_dir} has no model {name!r}; it has: {', '.join(sorted(models))}")
    return dict(models[name])


def read_manifest(models_dir: str | os.PathLike) -> dict:
    """The manifest as a plain dict `{"models": {name: entry}}`, validated by the export stage's loader."""
    from imloc.runtime.manifest import load_manifest

    manifest = load_manifest(models_dir)
    if not isinstance(manifest, dict):  # a manifest object: use its dict form
        manifest = manifest.to_dict() if hasattr(manifest, "to_dict") else vars(manifest)
    if "models" not in manifest:
        raise ModelError(f"manifest of {models_dir} lists no models")
    return manifest

