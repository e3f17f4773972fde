"""Reading a `*.imloc` map (the device's side of the format in `format`): memory-mapped, decoded lazily.

Opening reads only the header and the TOC (the records stay in the memory map), so its memory does not grow with
the image data; every blob is checked against its digest whenever it is read (and by `MapReader.verify()` for all).
Writing and editing maps is map packing's job (`imloc.maps.writer`).
"""

from __future__ import annotations

import json
import mmap
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from imloc.core.errors import ImlocError, InputError, MapFormatError
from imloc.core.geometry import CAMERA_MODELS, Camera, qvec_to_rotmat
from imloc.runtime.mapfile import codecs
from imloc.runtime.mapfile.format import (
    CAMERA_MODEL_IDS,
    HEADER,
    RECORDS,
    VALIDATE_CHUNK,
    MapImage,
    digest,
    parse_header,
    record_depth_range,
    validate_meta,
    validate_records,
)


class MapReader:
    """A memory-mapped `*.imloc` file. Only the header and TOC are read on open; blobs are checked
    against their digests and decoded when asked. Use as a context manager or call `close()`."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        try:
            self._file = open(self.path, "rb")
        except FileNotFoundError:
            raise MapFormatError(f"{self.path}: no such map file") from None
        except IsADirectoryError:
            raise MapFormatError(f"{self.path}: is a directory, not a map file") from None
        try:
            self.file_size = os.fstat(self._file.fileno()).st_size
            if self.file_size < HEADER.size:
                raise MapFormatError(f"{self.path}: {self.file_size} bytes is too short for a map (truncated?)")
            self._mm = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
            self._parse()
        except BaseException:
            self.close()
            raise
        self._name_index: dict[str, int] | None = None

    # --- parsing and validation (every failure is one MapFormatError naming the problem)

    def _fail(self, what: str) -> MapFormatError:
        return MapFormatError(f"{self.path}: {what}")

    def _parse(self) -> None:
        header, toc_digest = parse_header(self._mm[: HEADER.size], self.file_size, self._fail)
        self.version = header.version
        toc_offset, records_size, names_size = header.toc_offset, header.records_size, header.names_size
        toc_end = toc_offset + records_size + names_size + header.meta_size
        toc = memoryview(self._mm)[toc_offset:toc_end]
        try:
            if digest(toc) != toc_digest:
                raise self._fail("TOC checksum mismatch (corrupted table of contents)")
        finally:
            toc.release()
        self.num_images = header.num_images
        self.toc_offset = toc_offset
        self.records = np.frombuffer(self._mm, RECORDS[self.version], count=self.num_images, offset=toc_offset)
        self._names_offset = toc_offset + records_size
        self._names_size = names_size
        meta_at = self._names_offset + names_size
        try:
            meta = json.loads(self._mm[meta_at:toc_end].decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise self._fail(f"metadata is not valid UTF-8 JSON: {e}") from None
        for start in range(0, self.num_images, VALIDATE_CHUNK):  # chunks keep open's memory flat in N
            validate_records(self.records[start : start + VALIDATE_CHUNK], self.version, names_size, toc_offset,
                             self._fail)
        self.meta = validate_meta(meta, self.num_images, toc_offset, self._fail)

    # --- access

    def __len__(self) -> int:
        return self.num_images

    def __enter__(self) -> MapReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.records = None
        mm = getattr(self, "_mm", None)
        if mm is not None:
            try:
                mm.close()
            except BufferError:  # a caller still holds a view; the map closes when it is dropped
                pass
            self._mm = None
        if getattr(self, "_file", None) is not None:
            self._file.close()
            self._file = None

    @property
    def images(self) -> Sequence[MapImage]:
        """Lazy sequence of `MapImage` (built per access from the memory-mapped records)."""
        return _ImageList(self)

    @property
    def preset(self) -> str | None:
        return self.meta["preset"]

    @property
    def settings(self) -> dict:
        return self.meta["settings"]

    @property
    def descriptor_sets(self) -> list[str]:
        return sorted(self.meta["descriptor_sets"])

    def name(self, i: int) -> str:
        rec = self.records[self.position(i)]
        start = self._names_offset + int(rec["name_offset"])
        try:
            return self._mm[start : start + int(rec["name_size"])].decode("utf-8")
        except UnicodeDecodeError:
            raise self._fail(f"image {i}: name is not UTF-8") from None

    @property
    def names(self) -> list[str]:
        return [self.name(i) for i in range(self.num_images)]

    def index(self, name: str) -> int:
        """Position of the image called `name` (the name table is indexed on first use)."""
        if self._name_index is None:
            self._name_index = {}
            for i in range(self.num_images):
                if self._name_index.setdefault(self.name(i), i) != i:
                    raise self._fail(f"duplicate image name {self.name(i)!r}")
        if name not in self._name_index:
            raise InputError(f"no image called {name!r} in {self.path}")
        return self._name_index[name]

    def image(self, i: int | str) -> MapImage:
        i = self.position(i)
        rec = self.records[i]
        try:
            model = CAMERA_MODEL_IDS[int(rec["camera_model"])]
            params = tuple(float(v) for v in rec["camera_params"][: len(CAMERA_MODELS[model])])
            camera = Camera(model, int(rec["camera_width"]), int(rec["camera_height"]), params)
        except ImlocError as e:
            raise self._fail(f"image {i}: invalid camera: {e}") from None
        has_depth = bool(rec["has_depth"])
        return MapImage(
            name=self.name(i),
            camera=camera,
            R=qvec_to_rotmat(rec["qvec"]),
            t=np.array(rec["tvec"], dtype=np.float64),
            rgb_size=(int(rec["rgb_width"]), int(rec["rgb_height"])),
            depth_size=(int(rec["depth_width"]), int(rec["depth_height"])) if has_depth else None,
            depth_bits=int(rec["depth_bits"]) if has_depth else None,
            depth_range=record_depth_range(rec, self.version) if has_depth else None,
        )

    def rgb_camera(self, i: int | str) -> Camera:
        im = self.image(i)
        return im.camera.scaled(*im.rgb_size)

    def depth_camera(self, i: int | str) -> Camera | None:
        im = self.image(i)
        return im.camera.scaled(*im.depth_size) if im.depth_size else None

    def rgb_bytes(self, i: int | str) -> bytes:
        """The stored RGB blob (checksum verified)."""
        i = self.position(i)
        rec = self.records[i]
        return self.blob(int(rec["rgb_offset"]), int(rec["rgb_nbytes"]), bytes(rec["rgb_digest"]), f"RGB of image {i}")

    def rgb_digest(self, i: int | str) -> bytes:
        """The blake2b-128 digest of image `i`'s RGB blob, from the TOC (what the blob is checked against)."""
        return bytes(self.records[self.position(i)]["rgb_digest"])

    def depth_bytes(self, i: int | str) -> bytes | None:
        i = self.position(i)
        rec = self.records[i]
        if not rec["has_depth"]:
            return None
        return self.blob(
            int(rec["depth_offset"]), int(rec["depth_nbytes"]), bytes(rec["depth_digest"]), f"depth of image {i}"
        )

    def rgb(self, i: int | str) -> np.ndarray:
        """Decoded stored RGB, uint8 h x w x 3 (size `rgb_size`)."""
        i = self.position(i)
        rec = self.records[i]
        try:
            return codecs.decode_rgb(self.rgb_bytes(i), int(rec["rgb_width"]), int(rec["rgb_height"]))
        except MapFormatError as e:
            raise self._fail(f"image {i}: {e}") from None

    def depth(self, i: int | str) -> np.ndarray | None:
        """Decoded stored depth, float32 metres h x w (0.0 = invalid); None for an image without depth."""
        i = self.position(i)
        rec = self.records[i]
        blob = self.depth_bytes(i)
        if blob is None:
            return None
        w, h, bits = int(rec["depth_width"]), int(rec["depth_height"]), int(rec["depth_bits"])
        try:
            return codecs.decode_depth(blob, w, h, bits, record_depth_range(rec, self.version))
        except MapFormatError as e:
            raise self._fail(f"image {i}: {e}") from None

    def descriptor_bytes(self, name: str) -> bytes:
        ds = self._descriptor_set(name)
        return self.blob(ds["offset"], ds["nbytes"], bytes.fromhex(ds["blake2b"]), f"descriptor set {name!r}")

    def descriptor_view(self, name: str) -> np.ndarray:
        """Descriptor set `name` as stored: read-only float16 [num_images, dim] on the memory map (no copy; its
        checksum is verified first). Large maps search it in chunks instead of holding a float32 copy."""
        ds = self._descriptor_set(name)
        if self.num_images == 0:
            return np.zeros((0, ds["dim"]), "<f2")
        view = memoryview(self._mm)[ds["offset"] : ds["offset"] + ds["nbytes"]]
        if digest(view) != bytes.fromhex(ds["blake2b"]):
            view.release()
            raise self._fail(f"checksum mismatch in descriptor set {name!r} (corrupted data)")
        return np.frombuffer(view, "<f2").reshape(self.num_images, ds["dim"])

    def descriptors(self, name: str) -> np.ndarray:
        """Global descriptors of set `name`: float32 [num_images, dim]."""
        ds = self._descriptor_set(name)
        if self.num_images == 0:
            return np.zeros((0, ds["dim"]), np.float32)
        raw = np.frombuffer(self.descriptor_bytes(name), "<f2").reshape(self.num_images, ds["dim"])
        return raw.astype(np.float32)

    def descriptor_info(self, name: str) -> dict:
        return dict(self._descriptor_set(name).get("info", {}))

    def verify(self, decode: bool = False) -> None:
        """Check every blob against its checksum (and with `decode`, decode them and the cameras); the first
        failure is a MapFormatError."""
        for i in range(self.num_images):
            self.image(i)
        if self.num_images:
            self.index(self.name(0))  # builds the name index, which rejects duplicate names
        _, failed = self.check_blobs(decode)
        if failed:
            raise MapFormatError(failed[0][1])

    def check_blobs(self, decode: bool = False) -> tuple[int, list[tuple[str, str]]]:
        """(blobs checked, [(which blob, why)] of those failing their checksum, or with `decode` their decoding),
        in file order: a corrupt blob is reported, not the end of the check."""
        reads = (("RGB", self.rgb if decode else self.rgb_bytes), ("depth", self.depth if decode else self.depth_bytes))
        checked, failed = 0, []
        for i in range(self.num_images):
            for kind, read in reads:
                if kind == "depth" and not self.records[i]["has_depth"]:
                    continue
                checked += 1
                try:
                    read(i)
                except MapFormatError as e:
                    failed.append((f"{kind} of {self.name(i)} (image {i})", str(e)))
        for name in self.descriptor_sets:
            checked += 1
            try:
                self.descriptor_bytes(name)
            except MapFormatError as e:
                failed.append((f"descriptor set {name}", str(e)))
        return checked, failed

    def byte_counts(self) -> dict[str, int]:
        """Bytes by kind; `metadata` is everything else (header, TOC, padding), so parts sum to `total`."""
        r = self.records
        rgb = int(r["rgb_nbytes"].sum())
        depth = int(r["depth_nbytes"].sum())
        desc = sum(ds["nbytes"] for ds in self.meta["descriptor_sets"].values()) if self.num_images else 0
        return {
            "rgb": rgb,
            "depth": depth,
            "descriptors": desc,
            "metadata": self.file_size - rgb - depth - desc,
            "total": self.file_size,
        }

    def _descriptor_set(self, name: str) -> dict:
        if name not in self.meta["descriptor_sets"]:
            known = ", ".join(self.descriptor_sets) or "none"
            raise InputError(f"no descriptor set {name!r} in {self.path} (has: {known})")
        return self.meta["descriptor_sets"][name]

    def position(self, i: int | str) -> int:
        """The position of image `i`: an index (negative counts from the end) or a name."""
        if isinstance(i, str):
            return self.index(i)
        if not -self.num_images <= i < self.num_images:
            raise InputError(f"image index {i} out of range for a map of {self.num_images} images")
        return int(i) % self.num_images

    def blob(self, offset: int, nbytes: int, expected: bytes, what: str) -> bytes:
        """`nbytes` of the file at `offset`, checked against their digest `expected` (`what` names them in errors)."""
        data = self._mm[offset : offset + nbytes]
        if digest(data) != expected:
            raise self._fail(f"checksum mismatch in {what} (corrupted data)")
        return data


class _ImageList(Sequence):
    def __init__(self, reader: MapReader):
        self._reader = reader

    def __len__(self) -> int:
        return self._reader.num_images

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self._reader.image(j) for j in range(*i.indices(len(self)))]
        return self._reader.image(i)

    def __iter__(self) -> Iterator[MapImage]:
        return (self._reader.image(j) for j in range(len(self)))


def open_map(path: str | os.PathLike) -> MapReader:
    """Open a map lazily (header + TOC only). Raises MapFormatError for any malformed file."""
    return MapReader(path)
