"""ONNX Runtime sessions for the exported graphs: the one session factory, provider choice, thread counts.

`create_session` is how every part of the project opens a graph (the runtime, export parity, the benchmarks):
the options of `session_options` and denormals flushed on the calling thread (`Session`). `OnnxModel` adds
input checks and dtype casts; `load_model` opens a model of a models folder by name, checked against its
manifest (`imloc.runtime.manifest`). Device "auto" takes CUDA when onnxruntime-gpu is installed and a GPU
answers, else the CPU. An explicit device ("cpu", "cuda", "tensorrt", "openvino", "coreml", "directml") must
be available or it is an error, never a silent CPU fallback. `InferenceSession.run` is safe to call from
several threads at once, so one `OnnxModel` serves every thread of a `Localizer`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import onnxruntime as ort
from imloc.core.errors import ModelError
from imloc.core.parallel import note_thread_pools_started
from imloc.runtime.denormals import flush_denormals, keep_fp_state
from imloc.runtime.manifest import model_entry, read_manifest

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


def session_options(threads: int | None = None, inter_threads: int = 1, spinning: bool = False):
    """The ONNX Runtime options every session of the project uses on CPU (see `imloc bench export`): full graph
    optimisation, sequential execution, intra-op threads = all cores unless given, denormals flushed on the pool
    threads (`imloc.runtime.denormals` does the calling thread), and no spin-waiting workers: they burn the cores
    other sessions and threads need (measured: LighterGlue 1024 keypoints on a loaded 2-core machine 3.7 s
    spinning vs 2.3 s not; on an idle machine it makes no difference)."""
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.intra_op_num_threads = int(threads or (os.cpu_count() or 1))
    options.inter_op_num_threads = int(inter_threads)
    options.log_severity_level = 3  # warnings about unused initializers etc. are noise for users
    options.add_session_config_entry("session.set_denormal_as_zero", "1")
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return options


class Session:
    """An `onnxruntime.InferenceSession` whose `run` flushes denormals on the calling thread too
    (`imloc.runtime.denormals`); everything else is the session's own."""

    def __init__(self, session):
        self.session = session

    def run(self, output_names, feeds, run_options=None):
        with flush_denormals():
            return self.session.run(output_names, feeds, run_options)

    def __getattr__(self, name: str):
        return getattr(self.session, name)


def create_session(path: str | os.PathLike, threads: int | None = None, providers: list[str] | None = None,
                   inter_threads: int = 1) -> Session:
    """A `Session` on the graph at `path` with `session_options` (threads None / 0: all cores): created with the
    caller's floating-point state kept (ORT may set FTZ/DAZ on the creating thread for good), and noted for
    `imloc.core.parallel` (no forking after). ModelError when ONNX Runtime cannot load the graph."""
    with keep_fp_state():
        try:
            session = ort.InferenceSession(str(path), session_options(threads or None, inter_threads),
                                           providers=providers or ["CPUExecutionProvider"])
        except Exception as e:  # ORT raises its own exception types for corrupt or unsupported graphs
            raise ModelError(f"ONNX Runtime cannot load {path}: {e}") from e
    note_thread_pools_started()
    return Session(session)


def open_session(models_dir: str | os.PathLike, name: str, manifest: dict | None = None, threads: int | None = None,
                 providers: list[str] | None = None) -> Session:
    """`create_session` on model `name` of a models folder (its manifest verified, or `manifest` if given)."""
    entry = model_entry(manifest or read_manifest(models_dir), name)
    return create_session(Path(models_dir) / entry["file"], threads, providers)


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
        try:
            self.session = create_session(self.path, threads, providers, inter_threads)
        except ModelError as e:
            raise ModelError(f"model {self.name}: {e}") from e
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
        outputs = self.session.run(self.output_names, feeds)  # flushes denormals (Session)
        return dict(zip(self.output_names, outputs))


def load_model(models_dir: str | os.PathLike, name: str, device: str = "auto", threads: int = 0,
               manifest: dict | None = None):
    """Model `name` of a models folder: an `OnnxModel` for a one-graph entry, an `AdaptiveLightGlue` for a
    multi-graph matcher (its entry's `config.parts`), which takes the same call. `manifest`: the folder's
    manifest if the caller has read it already (else it is read and verified, once per file version)."""
    manifest = manifest or read_manifest(models_dir)
    spec = model_entry(manifest, name)
    if "parts" in spec.get("config", {}):
        from imloc.runtime.lightglue_adaptive import AdaptiveLightGlue

        return AdaptiveLightGlue(models_dir, name, device=device, threads=threads, manifest=manifest)
    return OnnxModel(Path(models_dir) / spec["file"], name=name, spec=spec, device=device, threads=threads)
