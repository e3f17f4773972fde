"""Writing `models/manifest.json`. Reading (with validation and sha256 checks) is the runtime's
torch-free `imloc.runtime.manifest.load_manifest`, re-exported here so both sides share one format."""

from __future__ import annotations

import fcntl
import json
import os
from contextlib import contextmanager
from pathlib import Path

from imloc.core.atomic import atomic_open
from imloc.runtime.manifest import FORMAT, MANIFEST_NAME, VERSION, load_manifest, sha256_file, validate_manifest

__all__ = ["load_manifest", "sha256_file", "update_manifest", "empty_manifest"]


def empty_manifest() -> dict:
    return {"format": FORMAT, "version": VERSION, "models": {}}


@contextmanager
def _locked(models_dir: Path):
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
        manifest = load_manifest(models_dir, verify=False) if path.exists() else empty_manifest()
        manifest["models"].update(entries)
        validate_manifest(manifest, str(path))
        with atomic_open(path) as f:
            json.dump(manifest, f, indent=2)
            f.write("\n")
    return manifest
