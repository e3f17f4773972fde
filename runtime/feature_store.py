"""Map-side features kept on disk between processes, so that a device's first query extracts only its own image.

A map stores RGB, not features: without this, a fresh process extracts the features of every map image its first
queries retrieve. `FeatureStore` keeps them as one `.npz` per map image and extraction setting, named by a digest of
all they depend on: the image's stored RGB (its blob digest in the map, which the reader checks the blob against),
the extractor graph's sha256, the size it was extracted at and the matcher's extraction options. So a re-packed map
with the same RGB reuses them and any other change misses. Files are written atomically and read with
`allow_pickle=False`, and carry a digest of their arrays that is checked on load: a file with other arrays than
expected, a failed digest or an unreadable one is ignored and rewritten. The folder is bounded (`max_bytes`, oldest
files go first).

Default folder `$XDG_CACHE_HOME/imloc/features`; `IMLOC_FEATURE_CACHE=0` turns it off, another value names the
folder. `Localizer.warm_up()` (and `imloc localize --warm-up`) fills it for every map image.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from pathlib import Path

import numpy as np
from imloc.core.atomic import atomic_path
from imloc.core.userdirs import user_cache

DEFAULT_MAX_BYTES = 2 * 1024**3
DIGEST = "_blake2b"  # the array holding the digest of all the others


def _digest(arrays: dict) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.digest()


def default_folder() -> Path | None:
    """The store's folder from `IMLOC_FEATURE_CACHE` (unset: the user cache; "0": None, no store)."""
    value = os.environ.get("IMLOC_FEATURE_CACHE", "")
    if value == "0":
        return None
    return Path(value) if value else user_cache("features")


FORMAT = 1  # of what an extractor's feature dict holds: a change of its arrays bumps it, so old files miss


def feature_key(*parts: object) -> str:
    """A file name for features that depend on `parts` (bytes, or anything with a stable `repr`) and FORMAT."""
    h = hashlib.blake2b(str(FORMAT).encode(), digest_size=20)
    for p in parts:
        h.update(p if isinstance(p, bytes) else repr(p).encode())
        h.update(b"\0")
    return h.hexdigest()


class FeatureStore:
    """A folder of feature files: `load(key) -> dict | None`, `save(key, feats)`. Safe to share between threads and
    processes (atomic renames; a lost race writes the same bytes twice)."""

    def __init__(self, folder: str | os.PathLike, max_bytes: int = DEFAULT_MAX_BYTES):
        self.folder, self.max_bytes = Path(folder), int(max_bytes)
        self._pruned = False

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.npz"

    def load(self, key: str, expected: set[str] | None = None) -> dict | None:
        """The arrays saved under `key`, or None when missing, unreadable, failing their digest or without exactly
        the `expected` names."""
        try:
            with np.load(self.path(key), allow_pickle=False) as z:
                feats = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile):
            return None
        stored = feats.pop(DIGEST, None)
        if stored is None or stored.tobytes() != _digest(feats):
            return None
        if expected is not None and set(feats) != expected:
            return None
        return feats

    def save(self, key: str, feats: dict) -> None:
        """Write the ndarray values of `feats` under `key` (a read-only or full disk only costs the speed-up)."""
        arrays = {k: v for k, v in feats.items() if isinstance(v, np.ndarray)}
        arrays[DIGEST] = np.frombuffer(_digest(arrays), np.uint8)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            with atomic_path(self.path(key), suffix=".npz") as tmp:
                with open(tmp, "wb") as f:
                    np.savez(f, **arrays)
            if not self._pruned:
                self._pruned = True
                self.prune()
        except OSError:
            pass

    def prune(self) -> None:
        """Remove the oldest files until the folder holds at most `max_bytes`."""
        files = []
        for p in self.folder.glob("*.npz"):
            try:
                st = p.stat()
            except OSError:
                continue
            files.append((st.st_mtime, st.st_size, p))
        total = sum(size for _, size, _ in files)
        for _, size, p in sorted(files):
            if total <= self.max_bytes:
                break
            p.unlink(missing_ok=True)
            total -= size
