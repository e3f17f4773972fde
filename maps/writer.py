"""Writing `*.imloc` maps (map packing's side of `imloc.runtime.mapfile.format`): new maps, edits and subsets.

Nothing touches the target until `commit()`, which writes a temporary file in the same folder, fsyncs it, renames
it over the target and fsyncs the folder. Kept images are copied as bytes (digest-checked, never re-encoded).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from imloc.core.atomic import atomic_open, fsync_dir
from imloc.core.errors import InputError, MapFormatError
from imloc.core.geometry import Camera, rotmat_to_qvec
from imloc.core.jsonio import json_default
from imloc.runtime.mapfile.codecs import DEPTH_BITS_ALLOWED, LEGACY_DEPTH_RANGE, check_depth_range
from imloc.runtime.mapfile.format import (
    CAMERA_MODEL_IDS,
    HEADER,
    MAX_CAMERA_PARAMS,
    MAX_DESCRIPTOR_DIM,
    MAX_META_BYTES,
    MAX_NAME_BYTES,
    RECORD,
    digest,
    pack_header,
    record_depth_range,
)
from imloc.runtime.mapfile.reader import MapReader, open_map


@dataclass
class EncodedImage:
    """An image ready for the container: pose, camera and already-encoded blobs."""

    name: str
    camera: Camera
    R: np.ndarray
    t: np.ndarray
    rgb: bytes
    rgb_size: tuple[int, int]
    depth: bytes | None = None
    depth_size: tuple[int, int] | None = None
    depth_bits: int = 8
    depth_range: tuple[float, float] = LEGACY_DEPTH_RANGE


@dataclass
class _Entry:
    """An image to write: its record fields and, per blob, new bytes or a span of the base map to copy."""

    name: str
    camera: Camera
    qvec: np.ndarray
    tvec: np.ndarray
    rgb_size: tuple[int, int]
    rgb: bytes | tuple[int, int, bytes]  # new bytes, or (offset, nbytes, digest) of a blob in the base map
    depth_size: tuple[int, int] | None
    depth: bytes | tuple[int, int, bytes] | None
    depth_bits: int
    depth_range: tuple[float, float]


class MapWriter:
    """Builds a new map or edits an existing one; nothing touches `path` until `commit()`, which
    writes a temporary file in the same folder, fsyncs it, renames it over `path` and fsyncs the
    folder. Kept images are copied as bytes (never re-encoded)."""

    def __init__(self, path: str | os.PathLike, base: MapReader | None = None, meta: dict | None = None):
        self.path = Path(path)
        self.base = base
        self._owns_base = False
        self._name_set: set[str] = set()
        self._entries: list[_Entry] = []
        # name -> {"dim", "info", "data": fp16 [N, D] array, or "span": (offset, nbytes, digest) in the base}
        self._descriptors: dict[str, dict] = {}
        self.meta = {"preset": None, "settings": {}, "created": {}}
        if base is not None:
            self.meta.update({k: v for k, v in base.meta.items() if k != "descriptor_sets"})
            for i in range(base.num_images):
                self._keep(base, i)
            for name, ds in base.meta["descriptor_sets"].items():
                span = (ds["offset"], ds["nbytes"], bytes.fromhex(ds["blake2b"]))
                self._descriptors[name] = {"dim": ds["dim"], "info": ds.get("info", {}), "span": span}
        if meta:
            self.meta.update(meta)

    def _keep(self, base: MapReader, i: int) -> None:
        """Append image `i` of `base` as it is stored: record fields copied, blobs as spans (never re-encoded)."""
        rec = base.records[i]
        im = base.image(i)
        if im.name in self._name_set:
            raise MapFormatError(f"{base.path}: duplicate image name {im.name!r}")
        has_depth = bool(rec["has_depth"])
        self._entries.append(
            _Entry(
                im.name, im.camera, np.array(rec["qvec"]), np.array(rec["tvec"]), im.rgb_size,
                (int(rec["rgb_offset"]), int(rec["rgb_nbytes"]), bytes(rec["rgb_digest"])), im.depth_size,
                (int(rec["depth_offset"]), int(rec["depth_nbytes"]), bytes(rec["depth_digest"]))
                if has_depth else None,
                int(rec["depth_bits"]) if has_depth else 8,
                record_depth_range(rec, base.version),
            )
        )  # fmt: skip
        self._name_set.add(im.name)

    @staticmethod
    def subset(path: str | os.PathLike, base: MapReader, indices: Sequence[int], meta: dict | None = None,
               views: dict[str, np.ndarray] | None = None) -> MapWriter:
        """A writer for a new map at `path` holding images `indices` of `base` (in that order) with their rows
        of every descriptor set: records and blobs copied exactly (a tile of a larger map, imloc.maps.tiles).
        `views`: {set: base.descriptor_view(set)} already checked, so many subsets hash each set once."""
        writer = MapWriter(path, meta={k: v for k, v in base.meta.items() if k != "descriptor_sets"})
        writer.base = base
        indices = [int(i) for i in indices]
        for i in indices:
            writer._keep(base, base.position(i))
        for name, ds in base.meta["descriptor_sets"].items():
            view = views[name] if views is not None else base.descriptor_view(name)
            rows = view[indices] if base.num_images else np.zeros((0, ds["dim"]), "<f2")
            writer._descriptors[name] = {"dim": ds["dim"], "info": ds.get("info", {}), "data": rows.astype("<f2")}
        if meta:
            writer.meta.update(meta)
        return writer

    @staticmethod
    def edit(path: str | os.PathLike) -> MapWriter:
        """A writer that starts from the map at `path` (which must verify) and replaces it on commit."""
        writer = MapWriter(path, base=open_map(path))
        writer._owns_base = True
        return writer

    @property
    def names(self) -> list[str]:
        return [e.name for e in self._entries]

    def add_image(self, image: EncodedImage, descriptors: dict[str, np.ndarray] | None = None) -> None:
        """Append an image; when the map has descriptor sets, `descriptors` gives its row [D] for each."""
        descriptors = dict(descriptors or {})
        if set(descriptors) != set(self._descriptors):
            raise InputError(
                f"image {image.name!r} needs descriptors for exactly the sets {sorted(self._descriptors)}, "
                f"got {sorted(descriptors)}"
            )
        rows = {}
        for set_name, vec in descriptors.items():
            v = np.asarray(vec, dtype=np.float32).reshape(-1)
            if v.shape[0] != self._descriptors[set_name]["dim"] or not np.all(np.isfinite(v)):
                raise InputError(f"descriptor of {image.name!r} for set {set_name!r} must be finite [D]")
            rows[set_name] = v
        if image.name in self._name_set:
            raise InputError(f"map already has an image called {image.name!r}")
        name_bytes = image.name.encode("utf-8")
        if not 1 <= len(name_bytes) <= MAX_NAME_BYTES:
            raise InputError(f"image name must be 1..{MAX_NAME_BYTES} UTF-8 bytes: {image.name!r}")
        if image.camera.model not in CAMERA_MODEL_IDS:
            raise InputError(f"camera model {image.camera.model} cannot be stored")
        R = np.asarray(image.R, dtype=np.float64)
        t = np.asarray(image.t, dtype=np.float64).reshape(3)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
            raise InputError(f"image {image.name!r}: pose must be a finite 3x3 R and 3-vector t")
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
            raise InputError(f"image {image.name!r}: R is not a rotation matrix")
        has_depth = image.depth is not None
        if has_depth and image.depth_bits not in DEPTH_BITS_ALLOWED:
            raise InputError(f"depth bits must be one of {DEPTH_BITS_ALLOWED}")
        depth_range = check_depth_range(image.depth_range) if has_depth else LEGACY_DEPTH_RANGE
        q = rotmat_to_qvec(R)
        self._entries.append(
            _Entry(
                image.name, image.camera, q / np.linalg.norm(q), t, tuple(image.rgb_size), bytes(image.rgb),
                tuple(image.depth_size) if has_depth else None, bytes(image.depth) if has_depth else None,
                image.depth_bits, depth_range,
            )
        )  # fmt: skip
        self._name_set.add(image.name)
        for set_name, v in rows.items():
            ds = self._descriptors[set_name]
            ds["data"] = np.concatenate([self._descriptor_array(set_name), v[None].astype("<f2")])
            ds.pop("span", None)

    def remove_image(self, name: str) -> None:
        """Drop an image (and its rows of every descriptor set)."""
        names = self.names
        if name not in names:
            raise InputError(f"no image called {name!r} in the map")
        i = names.index(name)
        for set_name, ds in self._descriptors.items():
            ds["data"] = np.delete(self._descriptor_array(set_name), i, axis=0)
            ds.pop("span", None)
        del self._entries[i]
        self._name_set.discard(name)

    def add_descriptor_set(self, name: str, descriptors: np.ndarray, info: dict | None = None) -> None:
        """Global descriptors [num_images, D] in image order, stored as float16."""
        d = np.asarray(descriptors)
        if not name or not isinstance(name, str):
            raise InputError("descriptor set needs a non-empty name")
        if d.ndim != 2 or d.shape[0] != len(self._entries) or not 1 <= d.shape[1] <= MAX_DESCRIPTOR_DIM:
            raise InputError(f"descriptor set {name!r} must be [{len(self._entries)}, D], got {d.shape}")
        if not np.all(np.isfinite(d)):
            raise InputError(f"descriptor set {name!r} has non-finite values")
        self._descriptors[name] = {"dim": int(d.shape[1]), "info": dict(info or {}), "data": d.astype("<f2")}

    def remove_descriptor_set(self, name: str) -> None:
        if self._descriptors.pop(name, None) is None:
            raise InputError(f"no descriptor set {name!r} in the map")

    def _descriptor_array(self, name: str) -> np.ndarray:
        ds = self._descriptors[name]
        if "data" in ds:
            return ds["data"]
        raw = self._base_span(*ds["span"])
        return np.frombuffer(raw, "<f2").reshape(-1, ds["dim"]).copy()

    def commit(self, on_write: Callable[[int], None] | None = None) -> Path:
        """Write everything atomically; returns the path. `on_write(bytes written so far)` runs after each blob and
        the TOC (tests interrupt a write there to prove atomicity)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(self.path, "wb", fsync=True) as f:
            self._write(f, on_write or _no_progress)
            if self._owns_base:
                self.base.close()
        fsync_dir(self.path.parent)
        return self.path

    def _write(self, f, on_write: Callable[[int], None]) -> None:
        f.write(b"\0" * HEADER.size)
        pos = HEADER.size
        records = np.zeros(len(self._entries), RECORD)
        names = bytearray()

        def put(blob: bytes | tuple[int, int, bytes]) -> tuple[int, int, bytes]:
            nonlocal pos
            data = blob if isinstance(blob, bytes) else self._base_span(*blob)
            f.write(data)
            at, pos = pos, pos + len(data)
            on_write(pos)
            return at, len(data), digest(data)

        for rec, e in zip(records, self._entries):
            nb = e.name.encode("utf-8")
            rec["name_offset"], rec["name_size"] = len(names), len(nb)
            names += nb
            rec["camera_model"] = CAMERA_MODEL_IDS.index(e.camera.model)
            rec["camera_width"], rec["camera_height"] = e.camera.width, e.camera.height
            params = np.zeros(MAX_CAMERA_PARAMS)
            params[: len(e.camera.params)] = e.camera.params
            rec["camera_params"], rec["qvec"], rec["tvec"] = params, e.qvec, e.tvec
            rec["rgb_width"], rec["rgb_height"] = e.rgb_size
            rec["rgb_offset"], rec["rgb_nbytes"], d = put(e.rgb)
            rec["rgb_digest"] = np.frombuffer(d, np.uint8)
            if e.depth is not None:
                rec["has_depth"], rec["depth_bits"] = 1, e.depth_bits
                rec["depth_width"], rec["depth_height"] = e.depth_size
                rec["depth_offset"], rec["depth_nbytes"], d = put(e.depth)
                rec["depth_digest"] = np.frombuffer(d, np.uint8)
                rec["depth_min"], rec["depth_max"] = e.depth_range
        sets = {}
        for name in sorted(self._descriptors):
            ds = self._descriptors[name]
            blob = ds["data"].astype("<f2").tobytes() if "data" in ds else ds["span"]
            at, nbytes, d = put(blob) if len(self._entries) else (HEADER.size, 0, digest(b""))
            sets[name] = {"dim": ds["dim"], "dtype": "float16", "offset": at, "nbytes": nbytes,
                          "blake2b": d.hex(), "info": ds["info"]}  # fmt: skip
        pad = (-pos) % 8
        f.write(b"\0" * pad)
        toc_offset = pos + pad
        meta = dict(self.meta, descriptor_sets=sets)
        meta_bytes = json.dumps(meta, sort_keys=True, separators=(",", ":"), default=_meta_json_default).encode("utf-8")
        if len(meta_bytes) > MAX_META_BYTES:
            raise InputError(f"map metadata is {len(meta_bytes)} bytes (limit {MAX_META_BYTES})")
        toc = records.tobytes() + bytes(names) + meta_bytes
        f.write(toc)
        on_write(toc_offset + len(toc))
        head = pack_header(len(records), toc_offset, records.nbytes, len(names), len(meta_bytes), toc)
        f.seek(0)
        f.write(head)

    def _base_span(self, offset: int, nbytes: int, expected: bytes) -> bytes:
        """Bytes of a base-map blob, checked against its digest so corruption is never copied."""
        return self.base.blob(offset, nbytes, expected, f"blob at {offset} of the base map")


def _no_progress(written: int) -> None:
    pass


def _meta_json_default(o):
    try:
        return json_default(o)
    except TypeError:
        raise InputError(f"map metadata holds a value JSON cannot store: {type(o).__name__}") from None




def add_descriptor_set(path: str | os.PathLike, name: str, descriptors: np.ndarray, info: dict | None = None) -> Path:
    """Add (or replace) descriptor set `name` ([num_images, D], stored fp16) in the map at `path`,
    atomically and without touching the image blobs."""
    writer = MapWriter.edit(path)
    writer.add_descriptor_set(name, descriptors, info)
    return writer.commit()


def remove_descriptor_set(path: str | os.PathLike, name: str) -> Path:
    writer = MapWriter.edit(path)
    writer.remove_descriptor_set(name)
    return writer.commit()
