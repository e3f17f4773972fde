"""The `*.imloc` map container: one file, memory-mapped, decoded lazily, edited atomically.

Layout (all integers little-endian), version 2 (version 1 is still read: its records lack the depth
range, and its depth codes span the fixed LEGACY_DEPTH_RANGE):

    [0, 96)            header (see HEADER below), crc32-protected
    [96, toc_offset)   blobs: JPEG XL RGB, JPEG XL depth codes, fp16 descriptor sets, back to back
    [toc_offset, ...)  zero padding to a multiple of 8, then the table of contents, which ends the file:
      records   num_images x RECORD (fixed binary layout, one per image, read zero-copy)
      names     UTF-8 image names, concatenated (records hold offset + size)
      meta      UTF-8 JSON object: {"preset", "settings", "created", "descriptor_sets": {name:
                {"dim", "dtype": "float16", "offset", "nbytes", "blake2b", "info"}}}; "created" may hold
                "undistorted" (imloc.maps.readers.undistort.undistortion_record)

The header stores the TOC's blake2b-128 digest; every blob has its own blake2b-128 digest in the
TOC, checked whenever the blob is read (and by `MapReader.verify()` for all). Opening reads only the
header and the TOC (the records stay in the memory map), so its memory does not grow with the image
data. Nothing is unpickled or evaluated: the TOC is numbers, UTF-8 and JSON, validated field by field.

Each record holds the depth range (lo, hi) its depth codes span (`codecs`: per image, float32).
Descriptor set `name` is one blob of float16 [num_images, dim] in image order.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import struct
import time
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from imloc.core.atomic import atomic_open, fsync_dir
from imloc.core.errors import ImlocError, InputError, MapFormatError
from imloc.core.geometry import CAMERA_MODELS, Camera, qvec_to_rotmat, rotmat_to_qvec
from imloc.core.jsonio import json_default
from imloc.maps import codecs

MAGIC = b"IMLOCMAP"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
# magic, version, header size, num_images, toc_offset, records_size, names_size, meta_size,
# record size, reserved, toc digest (blake2b-128), reserved, crc32 of the preceding 92 bytes
HEADER = struct.Struct("<8sII QQQQQ II 16s 12s I")
assert HEADER.size == 96

# Camera model ids are part of the file format: append only.
CAMERA_MODEL_IDS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
MAX_CAMERA_PARAMS = 8
RECORD_V1 = np.dtype(
    [
        ("name_offset", "<u8"),
        ("name_size", "<u4"),
        ("camera_model", "u1"),
        ("has_depth", "u1"),
        ("depth_bits", "u1"),
        ("reserved", "u1"),
        ("camera_width", "<u4"),
        ("camera_height", "<u4"),
        ("camera_params", "<f8", (MAX_CAMERA_PARAMS,)),
        ("qvec", "<f8", (4,)),
        ("tvec", "<f8", (3,)),
        ("rgb_width", "<u4"),
        ("rgb_height", "<u4"),
        ("rgb_offset", "<u8"),
        ("rgb_nbytes", "<u8"),
        ("rgb_digest", "u1", (16,)),
        ("depth_width", "<u4"),
        ("depth_height", "<u4"),
        ("depth_offset", "<u8"),
        ("depth_nbytes", "<u8"),
        ("depth_digest", "u1", (16,)),
    ]
)
RECORD = np.dtype(RECORD_V1.descr + [("depth_min", "<f4"), ("depth_max", "<f4")])
RECORDS = {1: RECORD_V1, 2: RECORD}
MAX_SIDE = 16384  # pixels, RGB and depth
MAX_META_BYTES = 16 << 20
MAX_NAME_BYTES = 4096
MAX_DESCRIPTOR_DIM = 1 << 16
# Decoded pixels a blob may claim: 1 Mpx for any blob, more only at <= 16384 pixels per stored byte
# (a flat, fully invalid 560x420 depth map is ~20 bytes; real images are far below this ratio).
FREE_PIXELS = 1 << 20
MAX_PIXELS_PER_BYTE = 1 << 14
VALIDATE_CHUNK = 4096  # records validated at a time: bounds open's scratch memory (~1 MB); 256 was 2.5-7x slower at 20K

# Test hook: IMLOC_MAP_WRITE_HOOK="exit:<bytes>" ends the process (os._exit) once that many bytes of
# the temporary file are written; "sleep:<seconds>" sleeps after each blob. Used to prove atomicity.
WRITE_HOOK_ENV = "IMLOC_MAP_WRITE_HOOK"


def digest(data: bytes | memoryview) -> bytes:
    """The blob checksum: blake2b with a 16-byte digest."""
    return hashlib.blake2b(data, digest_size=16).digest()


@dataclass(frozen=True)
class MapImage:
    """One map image as the TOC describes it. `camera` is at the original resolution;
    `rgb_size` / `depth_size` are the stored (width, height); depth_size is None without depth."""

    name: str
    camera: Camera
    R: np.ndarray
    t: np.ndarray
    rgb_size: tuple[int, int]
    depth_size: tuple[int, int] | None
    depth_bits: int | None
    depth_range: tuple[float, float] | None = None  # (lo, hi) metres the depth codes span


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
    depth_range: tuple[float, float] = codecs.LEGACY_DEPTH_RANGE


# --------------------------------------------------------------------------------------------- reading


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
        head = self._mm[: HEADER.size]
        (magic, version, header_size, n, toc_offset, records_size, names_size, meta_size, record_size, reserved0,
         toc_digest, reserved1, crc) = HEADER.unpack(head)  # fmt: skip
        if magic != MAGIC:
            raise self._fail(f"not an imloc map (magic {magic!r}, expected {MAGIC!r})")
        if zlib.crc32(head[: HEADER.size - 4]) != crc:
            raise self._fail("header checksum mismatch (corrupted header)")
        if version not in READABLE_VERSIONS:
            raise self._fail(f"unsupported format version {version} (this build reads versions "
                             f"{', '.join(map(str, READABLE_VERSIONS))})")
        self.version = int(version)
        record_dtype = RECORDS[self.version]
        if header_size != HEADER.size or record_size != record_dtype.itemsize or reserved0 or any(reserved1):
            raise self._fail(f"header fields inconsistent with format version {version}")
        if toc_offset < HEADER.size or toc_offset % 8 or toc_offset > self.file_size:
            raise self._fail(f"TOC offset {toc_offset} outside the file ({self.file_size} bytes)")
        if n > (self.file_size - toc_offset) // record_dtype.itemsize or records_size != n * record_dtype.itemsize:
            raise self._fail(f"image count {n} does not fit the file (truncated or corrupted)")
        if meta_size > MAX_META_BYTES or names_size > n * MAX_NAME_BYTES:
            raise self._fail("absurd TOC section sizes")
        toc_end = toc_offset + records_size + names_size + meta_size
        if toc_end != self.file_size:
            raise self._fail(f"file is {self.file_size} bytes but its TOC ends at {toc_end} (truncated or extended)")
        toc = memoryview(self._mm)[toc_offset:toc_end]
        try:
            if digest(toc) != toc_digest:
                raise self._fail("TOC checksum mismatch (corrupted table of contents)")
        finally:
            toc.release()
        self.num_images = int(n)
        self.toc_offset = int(toc_offset)
        self.records = np.frombuffer(self._mm, record_dtype, count=n, offset=toc_offset)
        self._names_offset = toc_offset + records_size
        self._names_size = names_size
        meta_at = self._names_offset + names_size
        try:
            meta = json.loads(self._mm[meta_at:toc_end].decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise self._fail(f"metadata is not valid UTF-8 JSON: {e}") from None
        for start in range(0, self.num_images, VALIDATE_CHUNK):  # chunks keep open's memory flat in N
            self._validate_records(self.records[start : start + VALIDATE_CHUNK])
        self.meta = self._validate_meta(meta)

    def _validate_records(self, r: np.ndarray) -> None:
        blob_end = self.toc_offset
        if np.any(r["name_size"] < 1) or np.any(r["name_size"] > MAX_NAME_BYTES):
            raise self._fail("image name sizes out of range")
        if np.any(r["name_offset"] > self._names_size) or np.any(r["name_offset"] + r["name_size"] > self._names_size):
            raise self._fail("image names point outside the name table")
        if np.any(r["camera_model"] >= len(CAMERA_MODEL_IDS)) or np.any(r["reserved"] != 0):
            raise self._fail("unknown camera model id")
        if np.any(r["has_depth"] > 1):
            raise self._fail("has_depth flag must be 0 or 1")
        for kind in ("camera", "rgb"):
            self._check_sides(r[f"{kind}_width"], r[f"{kind}_height"], kind)
        for field in ("camera_params", "qvec", "tvec"):
            if not np.all(np.isfinite(r[field])):
                raise self._fail(f"non-finite values in {field}")
        with np.errstate(over="ignore", invalid="ignore"):  # huge finite values overflow to inf: rejected below
            qn = np.linalg.norm(r["qvec"], axis=1)
        if np.any(np.abs(qn - 1.0) > 1e-6):
            raise self._fail("pose quaternions are not unit quaternions")
        self._check_blobs(r["rgb_offset"], r["rgb_nbytes"], blob_end, "RGB")
        self._check_pixels_per_byte(r["rgb_width"], r["rgb_height"], r["rgb_nbytes"], "RGB")
        d = r[r["has_depth"] == 1]
        self._check_sides(d["depth_width"], d["depth_height"], "depth")
        self._check_blobs(d["depth_offset"], d["depth_nbytes"], blob_end, "depth")
        self._check_pixels_per_byte(d["depth_width"], d["depth_height"], d["depth_nbytes"], "depth")
        if not np.all(np.isin(d["depth_bits"], codecs.DEPTH_BITS_ALLOWED)):
            raise self._fail(f"depth bits must be one of {codecs.DEPTH_BITS_ALLOWED}")
        if self.version >= 2:
            lo, hi = d["depth_min"], d["depth_max"]
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo > 0) and np.all(hi > lo)):
                raise self._fail("depth ranges must be finite with 0 < lo < hi")
        elif np.any(d["depth_bits"] > 8):
            raise self._fail("format version 1 stores 7- or 8-bit depth only")
        nd = r[r["has_depth"] == 0]
        if np.any(nd["depth_nbytes"]) or np.any(nd["depth_offset"]) or np.any(nd["depth_width"]):
            raise self._fail("depth fields set on an image without depth")
        if self.version >= 2 and (np.any(nd["depth_min"]) or np.any(nd["depth_max"])):
            raise self._fail("depth range set on an image without depth")

    def _check_sides(self, w: np.ndarray, h: np.ndarray, kind: str) -> None:
        if np.any(w < 1) or np.any(h < 1) or np.any(w > MAX_SIDE) or np.any(h > MAX_SIDE):
            raise self._fail(f"{kind} sizes outside 1..{MAX_SIDE} pixels")

    def _check_pixels_per_byte(self, w: np.ndarray, h: np.ndarray, nbytes: np.ndarray, kind: str) -> None:
        # A few bytes claiming a huge image would make the decoder allocate what the file cannot justify.
        if np.any(w.astype(np.uint64) * h > np.maximum(FREE_PIXELS, nbytes * MAX_PIXELS_PER_BYTE)):
            raise self._fail(f"{kind} sizes too large for their blob sizes")

    def _check_blobs(self, offset: np.ndarray, nbytes: np.ndarray, end: int, kind: str) -> None:
        if np.any(offset < HEADER.size) or np.any(nbytes < 1) or np.any(nbytes > end) or np.any(offset > end):
            raise self._fail(f"{kind} blob offsets outside the file")
        if np.any(offset + nbytes > end):
            raise self._fail(f"{kind} blobs extend past the blob region (truncated or corrupted)")

    def _validate_meta(self, meta: object) -> dict:
        if not isinstance(meta, dict):
            raise self._fail("metadata must be a JSON object")
        fields = (("preset", (str, type(None))), ("settings", dict), ("created", dict), ("descriptor_sets", dict))
        for key, kind in fields:
            if key not in meta or not isinstance(meta[key], kind):
                raise self._fail(f"metadata field {key!r} missing or of the wrong type")
        for name, ds in meta["descriptor_sets"].items():
            if not isinstance(ds, dict):
                raise self._fail(f"descriptor set {name!r} must be an object")
            dim, off, nb = ds.get("dim"), ds.get("offset"), ds.get("nbytes")
            if not all(type(v) is int for v in (dim, off, nb)) or not 1 <= dim <= MAX_DESCRIPTOR_DIM:
                raise self._fail(f"descriptor set {name!r}: dim/offset/nbytes must be integers (dim 1..65536)")
            if ds.get("dtype") != "float16" or not isinstance(ds.get("info", {}), dict):
                raise self._fail(f"descriptor set {name!r}: dtype must be float16 and info an object")
            if nb != self.num_images * dim * 2:
                raise self._fail(f"descriptor set {name!r}: {nb} bytes for {self.num_images} x {dim} fp16")
            if self.num_images and (off < HEADER.size or off + nb > self.toc_offset):
                raise self._fail(f"descriptor set {name!r} lies outside the blob region")
            if not _is_hex_digest(ds.get("blake2b")):
                raise self._fail(f"descriptor set {name!r}: bad checksum field")
        return meta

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
        rec = self.records[self._index(i)]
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
        i = self._index(i)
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
            depth_range=self._depth_range(rec) if has_depth else None,
        )

    def _depth_range(self, rec) -> tuple[float, float]:
        if self.version == 1:
            return codecs.LEGACY_DEPTH_RANGE
        return float(rec["depth_min"]), float(rec["depth_max"])

    def rgb_camera(self, i: int | str) -> Camera:
        im = self.image(i)
        return im.camera.scaled(*im.rgb_size)

    def depth_camera(self, i: int | str) -> Camera | None:
        im = self.image(i)
        return im.camera.scaled(*im.depth_size) if im.depth_size else None

    def rgb_bytes(self, i: int | str) -> bytes:
        """The stored RGB blob (checksum verified)."""
        i = self._index(i)
        rec = self.records[i]
        return self._blob(int(rec["rgb_offset"]), int(rec["rgb_nbytes"]), bytes(rec["rgb_digest"]), f"RGB of image {i}")

    def rgb_digest(self, i: int | str) -> bytes:
        """The blake2b-128 digest of image `i`'s RGB blob, from the TOC (what the blob is checked against)."""
        return bytes(self.records[self._index(i)]["rgb_digest"])

    def depth_bytes(self, i: int | str) -> bytes | None:
        i = self._index(i)
        rec = self.records[i]
        if not rec["has_depth"]:
            return None
        return self._blob(
            int(rec["depth_offset"]), int(rec["depth_nbytes"]), bytes(rec["depth_digest"]), f"depth of image {i}"
        )

    def rgb(self, i: int | str) -> np.ndarray:
        """Decoded stored RGB, uint8 h x w x 3 (size `rgb_size`)."""
        i = self._index(i)
        rec = self.records[i]
        try:
            return codecs.decode_rgb(self.rgb_bytes(i), int(rec["rgb_width"]), int(rec["rgb_height"]))
        except MapFormatError as e:
            raise self._fail(f"image {i}: {e}") from None

    def depth(self, i: int | str) -> np.ndarray | None:
        """Decoded stored depth, float32 metres h x w (0.0 = invalid); None for an image without depth."""
        i = self._index(i)
        rec = self.records[i]
        blob = self.depth_bytes(i)
        if blob is None:
            return None
        w, h, bits = int(rec["depth_width"]), int(rec["depth_height"]), int(rec["depth_bits"])
        try:
            return codecs.decode_depth(blob, w, h, bits, self._depth_range(rec))
        except MapFormatError as e:
            raise self._fail(f"image {i}: {e}") from None

    def descriptor_bytes(self, name: str) -> bytes:
        ds = self._descriptor_set(name)
        return self._blob(ds["offset"], ds["nbytes"], bytes.fromhex(ds["blake2b"]), f"descriptor set {name!r}")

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

    def _index(self, i: int | str) -> int:
        if isinstance(i, str):
            return self.index(i)
        if not -self.num_images <= i < self.num_images:
            raise InputError(f"image index {i} out of range for a map of {self.num_images} images")
        return int(i) % self.num_images

    def _blob(self, offset: int, nbytes: int, expected: bytes, what: str) -> bytes:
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


def depth_source(meta: dict) -> str | None:
    """The depth a map (or a tile set's index) was packed with, from its meta `created.depth`: sensor, triangulate
    or fused; None when unrecorded."""
    return (meta.get("created") or {}).get("depth")


def open_map(path: str | os.PathLike) -> MapReader:
    """Open a map lazily (header + TOC only). Raises MapFormatError for any malformed file."""
    return MapReader(path)


def _is_hex_digest(v: object) -> bool:
    if not isinstance(v, str) or len(v) != 32:
        return False
    try:
        bytes.fromhex(v)
    except ValueError:
        return False
    return True


# --------------------------------------------------------------------------------------------- writing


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
                base._depth_range(rec),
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
            writer._keep(base, base._index(i))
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
        if has_depth and image.depth_bits not in codecs.DEPTH_BITS_ALLOWED:
            raise InputError(f"depth bits must be one of {codecs.DEPTH_BITS_ALLOWED}")
        depth_range = codecs.check_depth_range(image.depth_range) if has_depth else codecs.LEGACY_DEPTH_RANGE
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

    def commit(self) -> Path:
        """Write everything atomically; returns the path."""
        hook = _WriteHook.from_env()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(self.path, "wb", fsync=True) as f:
            self._write(f, hook)
            if self._owns_base:
                self.base.close()
        fsync_dir(self.path.parent)
        return self.path

    def _write(self, f, hook: _WriteHook) -> None:
        f.write(b"\0" * HEADER.size)
        pos = HEADER.size
        records = np.zeros(len(self._entries), RECORD)
        names = bytearray()

        def put(blob: bytes | tuple[int, int, bytes]) -> tuple[int, int, bytes]:
            nonlocal pos
            data = blob if isinstance(blob, bytes) else self._base_span(*blob)
            f.write(data)
            at, pos = pos, pos + len(data)
            hook.after_write(pos)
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
        hook.after_write(toc_offset + len(toc))
        head = HEADER.pack(
            MAGIC, FORMAT_VERSION, HEADER.size, len(records), toc_offset, records.nbytes, len(names),
            len(meta_bytes), RECORD.itemsize, 0, digest(toc), b"\0" * 12, 0,
        )  # fmt: skip
        head = head[:-4] + struct.pack("<I", zlib.crc32(head[:-4]))
        f.seek(0)
        f.write(head)

    def _base_span(self, offset: int, nbytes: int, expected: bytes) -> bytes:
        """Bytes of a base-map blob, checked against its digest so corruption is never copied."""
        return self.base._blob(offset, nbytes, expected, f"blob at {offset} of the base map")


def write_map(path: str | os.PathLike, images: Iterable[EncodedImage], meta: dict | None = None) -> Path:
    """Write a new map of `images` atomically (replacing any file at `path`)."""
    w = MapWriter(path, meta=meta)
    for im in images:
        w.add_image(im)
    return w.commit()


def _meta_json_default(o):
    try:
        return json_default(o)
    except TypeError:
        raise InputError(f"map metadata holds a value JSON cannot store: {type(o).__name__}") from None




class _WriteHook:
    def __init__(self, exit_at: int | None = None, sleep_s: float = 0.0):
        self.exit_at, self.sleep_s = exit_at, sleep_s

    @staticmethod
    def from_env() -> _WriteHook:
        spec = os.environ.get(WRITE_HOOK_ENV, "")
        if not spec:
            return _WriteHook()
        kind, _, value = spec.partition(":")
        if kind == "exit":
            return _WriteHook(exit_at=int(value))
        if kind == "sleep":
            return _WriteHook(sleep_s=float(value))
        raise InputError(f"{WRITE_HOOK_ENV} must be exit:<bytes> or sleep:<seconds>, got {spec!r}")

    def after_write(self, written: int) -> None:
        if self.exit_at is not None and written >= self.exit_at:
            os._exit(86)
        if self.sleep_s:
            time.sleep(self.sleep_s)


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
