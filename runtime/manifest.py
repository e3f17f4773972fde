"""`models/manifest.json`, the one module that reads, validates and writes it (torch-free).

Manifest format (docs/COMPONENTS.md, "Export"):
    {"format": "imloc-models", "version": 1, "models": {NAME: ENTRY, ...}}
ENTRY: kind, file, opset, inputs, outputs (name, shape, dtype, meaning), resolution [H, W], config,
sha256 (of the .onnx file), weights_sha256, package_version, precision, padded.

`read_manifest` parses a folder's manifest once per version of the file and checks each graph's sha256 once
per version of the graph (both keyed on path, size and mtime_ns), so a Localizer, its retriever and every
worker share one read and one hash per graph. `update_manifest` is what `imloc export` writes with.
"""

from __future__ import annotations

import copy
import fcntl
import json
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from imloc.core.atomic import atomic_open
from imloc.core.digest import sha256_file
from imloc.core.errors import ModelError

MANIFEST_NAME = "manifest.json"
FORMAT = "imloc-models"
VERSION = 1
KINDS = ("extractor", "matcher", "dense_matcher", "retrieval")
REQUIRED_KEYS = ("kind", "file", "opset", "inputs", "outputs", "config", "sha256")
# A file modified this recently may be rewritten within the same filesystem timestamp tick (coarse clocks): its
# size and mtime would not tell the versions apart, so its digest is not cached (git's "racy" entries)
_RACY_NS = 2_000_000_000

_lock = threading.Lock()
_digests: dict[tuple[str, int, int], str] = {}  # (resolved path, size, mtime_ns) -> sha256 hex
_manifests: dict[tuple[str, int, int], dict] = {}  # the same key of manifest.json -> parsed, validated manifest



def _file_key(path: Path) -> tuple[str, int, int]:
    st = path.stat()
    return str(path.resolve()), st.st_size, st.st_mtime_ns


def graph_sha256(path: str | os.PathLike) -> str:
    """sha256 of a graph, hashed once per version of the file (size + mtime_ns): verifying a folder again is free."""
    path = Path(path)
    key = _file_key(path)
    with _lock:
        digest = _digests.get(key)
    if digest is None:
        started = time.time_ns()
        digest = sha256_file(path)
        if key[2] < started - _RACY_NS:
            with _lock:
                _digests[key] = digest
    return digest


def clear_caches() -> None:
    """Forget every parsed manifest and graph digest (tests; a process that rewrites graphs in place)."""
    with _lock:
        _digests.clear()
        _manifests.clear()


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


def _parse(path: Path) -> dict:
    key = _file_key(path)
    with _lock:
        cached = _manifests.get(key)
    if cached is None:
        try:
            cached = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ModelError(f"{path}: not valid JSON ({e})") from None
        validate_manifest(cached, str(path))
        if key[2] < time.time_ns() - _RACY_NS:
            with _lock:
                _manifests[key] = cached
    return copy.deepcopy(cached)  # callers may edit their copy


def read_manifest(models_dir: str | os.PathLike, verify: bool = True) -> dict:
    """The validated manifest of `models_dir` as a dict (a copy the caller may change). With `verify`, every
    listed graph must exist and match its sha256 (a stale or truncated .onnx is reported, not run)."""
    models_dir = Path(models_dir)
    path = models_dir / MANIFEST_NAME
    if not path.is_file():
        raise ModelError(f"no {MANIFEST_NAME} in {models_dir} (run `imloc export`)")
    manifest = _parse(path)
    if verify:
        for name, entry in manifest["models"].items():
            graph = models_dir / entry["file"]
            if not graph.is_file():
                raise ModelError(f"{path}: model {name!r} file {entry['file']} is missing")
            if graph_sha256(graph) != entry["sha256"]:
                raise ModelError(f"{path}: model {name!r} file {entry['file']} does not match its sha256 (re-export)")
    return manifest


def model_entry(manifest: dict, name: str) -> dict:
    """The entry of model `name`; ModelError naming the models the manifest has."""
    try:
        return manifest["models"][name]
    except KeyError:
        have = ", ".join(sorted(manifest["models"])) or "none"
        raise ModelError(f"model {name!r} is not in the manifest (have: {have})") from None


# -- writing (imloc export) ---------------------------------------------------------------------------------
def empty_manifest() -> dict:
    return {"format": FORMAT, "version": VERSION, "models": {}}


@contextmanager
def _locked(models_dir: Path) -> Iterator[None]:
    """Serialise concurrent `imloc export` runs into the same folder. The lock is taken on the folder
    itself, so no lock file is left behind."""
    fd = os.open(models_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def update_manifest(models_dir: str | os.PathLike, entries: dict[str, dict]) -> dict:
    """Add or replace `entries` in `models_dir/manifest.json`, atomically (temp file + rename).
    An existing manifest that is unreadable is an error, not silently overwritten."""
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    with _locked(models_dir):
        path = models_dir / MANIFEST_NAME
        manifest = read_manifest(models_dir, verify=False) if path.exists() else empty_manifest()
        manifest["models"].update(entries)
        validate_manifest(manifest, str(path))
        with atomic_open(path) as f:
            json.dump(manifest, f, indent=2)
            f.write("\n")
    return manifest
