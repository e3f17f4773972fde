"""ONNX Runtime sessions for the exported graphs: the one session factory, provider choice, thread counts.

`create_session` is how every part of the project opens a graph (the runtime, export parity, the benchmarks):
the options of `session_options` and denormals flushed on the calling thread (`Session`). `OnnxModel` adds
input checks and dtype casts; `imloc.runtime.models.load_model` opens a model of a models folder by name.
Device "auto" takes CUDA when onnxruntime-gpu is installed and a GPU answers, else the CPU. An explicit device
("cpu", "cuda", "tensorrt", "openvino", "coreml", "directml") must be available or it is an error, never a silent
CPU fallback. `InferenceSession.run` is safe to call from several threads at once, so one `OnnxModel` serves every
thread of a `Localizer`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import onnxruntime as ort
from imloc.core.errors import ModelError
from imloc.core.parallel import note_thread_pools_started
from imloc.core.userdirs import user_cache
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


def session_options(threads: int | None = None, inter_threads: int = 1, spinning: bool = False,
                    shared_arena: bool = True):
    """The ONNX Runtime options every session of the project uses on CPU (see `imloc bench export`): full graph
    optimisation, sequential execution, intra-op threads = all cores unless given, denormals flushed on the pool
    threads (`imloc.runtime.denormals` does the calling thread), and no spin-waiting workers: they burn the cores
    other sessions and threads need on a loaded machine (RESULTS "Figures from comments").

    Memory (RESULTS "Footprint and int8 models"): all CPU sessions of the process share ONE arena
    (`session.use_env_allocators`, registered once) instead of one arena each, which kept every model's peak
    activations resident; memory patterns are off (they pre-plan one block per run on top of the arena). Together they
    lower the peak RSS, poses bit-identical. The matcher graphs lose no speed to either and memory patterns would raise
    a LightGlue session's peak by ~280 MiB, so they get these options too (RESULTS "Matcher speed regression").
    """
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.intra_op_num_threads = int(threads or (os.cpu_count() or 1))
    options.inter_op_num_threads = int(inter_threads)
    options.log_severity_level = 3  # warnings about unused initializers etc. are noise for users
    options.add_session_config_entry("session.set_denormal_as_zero", "1")
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    if shared_arena:
        _register_shared_cpu_arena()
        options.add_session_config_entry("session.use_env_allocators", "1")
        options.enable_mem_pattern = False
    return options


_SHARED_ARENA = []


def _register_shared_cpu_arena() -> None:
    """One CPU arena in the ONNX Runtime environment for every session that opts in (once per process)."""
    if not _SHARED_ARENA:
        info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
        try:  # OrtArenaCfg(max_mem 0 = unlimited, extend strategy 0 = next power of two, defaults)
            ort.create_and_register_allocator(info, ort.OrtArenaCfg(0, 0, -1, -1))
        except Exception as e:  # already registered (a race, or another library): share that one
            if "already" not in str(e).lower():
                raise
        _SHARED_ARENA.append(info)


def optimized_graph_cache(path: str | os.PathLike, providers: list[str] | None) -> Path | None:
    """Where the CPU-optimised form of the graph at `path` is cached (ONNX Runtime's `optimized_model_filepath`):
    the user cache, keyed by the graph file (path, size, mtime), the ORT version and this CPU (the NCHWc layout it
    picks is hardware-specific). Loading it skips graph optimisation (outputs bit-identical; the start-time saving:
    RESULTS "Footprint and int8 models"). None: not cached (other providers, IMLOC_ORT_CACHE=0)."""
    import hashlib
    import platform

    if os.environ.get("IMLOC_ORT_CACHE", "1") == "0" or list(providers or ["CPUExecutionProvider"]) != [
            "CPUExecutionProvider"]:
        return None
    root = user_cache("ort")
    stat = Path(path).stat()
    key = hashlib.sha256(f"{Path(path).resolve()}|{stat.st_size}|{stat.st_mtime_ns}".encode()).hexdigest()[:16]
    cpu = hashlib.sha256(f"{ort.__version__}|{platform.machine()}|{_cpu_flags()}".encode()).hexdigest()[:12]
    return root / f"{Path(path).stem}-{key}-{cpu}.onnx"


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        return ""


def _prune(folder: Path, keep: int = 32) -> None:
    """Bound the optimised-graph cache: the `keep` most recently written entries stay."""
    entries = sorted(folder.glob("*.onnx"), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in entries[keep:]:
        old.unlink(missing_ok=True)


def _new_session(path: str | os.PathLike, threads: int | None, providers: list[str], inter_threads: int):
    """InferenceSession with `session_options`, through the optimised-graph cache where it applies."""
    options = session_options(threads, inter_threads)
    cache = optimized_graph_cache(path, providers)
    if cache is not None and cache.is_file():
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # optimised already
        try:
            return ort.InferenceSession(str(cache), options, providers=providers)
        except Exception:  # a stale or broken cache entry: optimise the original again
            options = session_options(threads, inter_threads)
    tmp = None
    if cache is not None:  # ORT writes the optimised graph while creating the session; renamed when whole
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_name(f"{cache.name}.{os.getpid()}.tmp")
        options.optimized_model_filepath = str(tmp)
    session = ort.InferenceSession(str(path), options, providers=providers)
    if tmp is not None and tmp.is_file():
        os.replace(tmp, cache)
        _prune(cache.parent)
    return session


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
            session = _new_session(path, threads or None, providers or ["CPUExecutionProvider"], inter_threads)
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
