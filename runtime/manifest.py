"""Reading `models/manifest.json` (written by `imloc export`) without torch, and the ONNX Runtime
session options the runtime should use for those graphs.

Manifest format (docs/ARCHITECTURE.md, "Export"):
    {"format": "imloc-models", "version": 1, "models": {NAME: ENTRY, ...}}
ENTRY: kind, file, opset, inputs, outputs (name, shape, dtype, meaning), resolution [H, W], config,
sha256 (of the .onnx file), weights_sha256, package_version, precision, padded.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from imloc.core.errors import ModelError
from imloc.core.parallel import note_thread_pools_started
from imloc.runtime.denormals import flush_denormals, keep_fp_state

MANIFEST_NAME = "manifest.json"
FORMAT = "imloc-models"
VERSION = 1
KINDS = ("extractor", "matcher", "dense_matcher", "retrieval")
REQUIRED_KEYS = ("kind", "file", "opset", "inputs", "outputs", "config", "sha256")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def validate_manifest(manifest: dict, where: str = "manifest") -> None:
    """Structure checks only (no files touched). Raises ModelError naming the first problem."""
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ModelError(f"{where}: not an imloc models manifest (format must be {FORMAT!r})")
    if manifest.get("version") != VERSION:
        raise ModelError(f"{where}: unsupported manifest version {manifest.get('version')!r} (expected {VERSION})")
    models = manifest.get("models")
    if not isinstance(models, dict):
        raise ModelError(f"{where}: 'models' must be an object")
    for name, entry in models.items():
        if not isinstance(entry, dict):
            raise ModelError(f"{where}: model {name!r} is not an object")
        missing = [k for k in REQUIRED_KEYS if k not in entry]
        if missing:
            raise ModelError(f"{where}: model {name!r} lacks {', '.join(missing)}")
        if entry["kind"] not in KINDS:
            raise ModelError(f"{where}: model {name!r} has unknown kind {entry['kind']!r}")
        for side in ("inputs", "outputs"):
            for io in entry[side]:
                if not {"name", "shape", "dtype"} <= set(io):
                    raise ModelError(f"{where}: model {name!r} {side} entry {io!r} needs name, shape, dtype")


def load_manifest(models_dir: str | os.PathLike, verify: bool = True) -> dict:
    """Read and validate `models_dir/manifest.json`. With `verify`, every listed graph must exist and
    match its sha256 (a stale or truncated .onnx is reported, not run). Returns the manifest dict."""
    models_dir = Path(models_dir)
    path = models_dir / MANIFEST_NAME
    if not path.is_file():
        raise ModelError(f"no {MANIFEST_NAME} in {models_dir} (run `imloc export`)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelError(f"{path}: not valid JSON ({e})") from None
    validate_manifest(manifest, str(path))
    if verify:
        for name, entry in manifest["models"].items():
            graph = models_dir / entry["file"]
            if not graph.is_file():
                raise ModelError(f"{path}: model {name!r} file {entry['file']} is missing")
            if sha256_file(graph) != entry["sha256"]:
                raise ModelError(f"{path}: model {name!r} file {entry['file']} does not match its sha256 (re-export)")
    return manifest


def model_entry(manifest: dict, name: str) -> dict:
    try:
        return manifest["models"][name]
    except KeyError:
        have = ", ".join(sorted(manifest["models"])) or "none"
        raise ModelError(f"model {name!r} is not in the manifest (have: {have})") from None


def session_options(threads: int | None = None, inter_threads: int = 1, spinning: bool = False):
    """The ONNX Runtime options every session of the project uses on CPU (see `imloc bench export`): full graph
    optimisation, sequential execution, intra-op threads = all cores unless given, denormals flushed on the pool
    threads (`imloc.runtime.denormals` does the calling thread), and no spin-waiting workers: they burn the cores
    other sessions and threads need (measured: LighterGlue 1024 keypoints on a loaded 2-core machine 3.7 s
    spinning vs 2.3 s not; on an idle machine it makes no difference)."""
    import onnxruntime as ort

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
    """A `Session` on the graph at `path` with `session_options`: created with the caller's floating-point state
    kept (ORT may set FTZ/DAZ on the creating thread for good), and noted for `maps.parallel` (no forking after)."""
    import onnxruntime as ort

    with keep_fp_state():
        session = ort.InferenceSession(str(path), session_options(threads, inter_threads),
                                       providers=providers or ["CPUExecutionProvider"])
    note_thread_pools_started()
    return Session(session)


def open_session(models_dir: str | os.PathLike, name: str, manifest: dict | None = None, threads: int | None = None,
                 providers: list[str] | None = None) -> Session:
    """A `Session` (InferenceSession with denormal flushing) for model `name` with the default options."""
    manifest = manifest or load_manifest(models_dir)
    entry = model_entry(manifest, name)
    return create_session(Path(models_dir) / entry["file"], threads, providers)
