"""The `*.imloc` map format: constants, binary structs and the checks a file must pass. One home for what a map
file is; `reader` (the device's) and `imloc.maps.writer` (map packing) both follow it.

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
TOC, checked whenever the blob is read. Nothing is unpickled or evaluated: the TOC is numbers, UTF-8 and JSON,
validated field by field (every failure is one MapFormatError naming the problem).

Each record holds the depth range (lo, hi) its depth codes span (`codecs`: per image, float32).
Descriptor set `name` is one blob of float16 [num_images, dim] in image order.
"""

from __future__ import annotations

import hashlib
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from imloc.core.errors import MapFormatError
from imloc.core.geometry import Camera
from imloc.runtime.mapfile.codecs import DEPTH_BITS_ALLOWED, LEGACY_DEPTH_RANGE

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
# Records validated at a time: bounds open's scratch memory and stays fast (RESULTS "Figures from comments").
VALIDATE_CHUNK = 4096

Fail = Callable[[str], MapFormatError]  # what -> the error naming the file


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


@dataclass(frozen=True)
class Header:
    """The fields of a checked header."""

    version: int
    num_images: int
    toc_offset: int
    records_size: int
    names_size: int
    meta_size: int


def pack_header(num_images: int, toc_offset: int, records_size: int, names_size: int, meta_size: int,
                toc: bytes) -> bytes:
    """The 96-byte header of a version FORMAT_VERSION map whose table of contents is `toc`."""
    head = HEADER.pack(
        MAGIC, FORMAT_VERSION, HEADER.size, num_images, toc_offset, records_size, names_size, meta_size,
        RECORD.itemsize, 0, digest(toc), b"\0" * 12, 0,
    )  # fmt: skip
    return head[:-4] + struct.pack("<I", zlib.crc32(head[:-4]))


def parse_header(head: bytes, file_size: int, fail: Fail) -> tuple[Header, bytes]:
    """The checked header of a `file_size`-byte map and the TOC digest it records."""
    (magic, version, header_size, n, toc_offset, records_size, names_size, meta_size, record_size, reserved0,
     toc_digest, reserved1, crc) = HEADER.unpack(head)  # fmt: skip
    if magic != MAGIC:
        raise fail(f"not an imloc map (magic {magic!r}, expected {MAGIC!r})")
    if zlib.crc32(head[: HEADER.size - 4]) != crc:
        raise fail("header checksum mismatch (corrupted header)")
    if version not in READABLE_VERSIONS:
        raise fail(f"unsupported format version {version} (this build reads versions "
                   f"{', '.join(map(str, READABLE_VERSIONS))})")
    record_dtype = RECORDS[version]
    if header_size != HEADER.size or record_size != record_dtype.itemsize or reserved0 or any(reserved1):
        raise fail(f"header fields inconsistent with format version {version}")
    if toc_offset < HEADER.size or toc_offset % 8 or toc_offset > file_size:
        raise fail(f"TOC offset {toc_offset} outside the file ({file_size} bytes)")
    if n > (file_size - toc_offset) // record_dtype.itemsize or records_size != n * record_dtype.itemsize:
        raise fail(f"image count {n} does not fit the file (truncated or corrupted)")
    if meta_size > MAX_META_BYTES or names_size > n * MAX_NAME_BYTES:
        raise fail("absurd TOC section sizes")
    toc_end = toc_offset + records_size + names_size + meta_size
    if toc_end != file_size:
        raise fail(f"file is {file_size} bytes but its TOC ends at {toc_end} (truncated or extended)")
    return Header(int(version), int(n), int(toc_offset), int(records_size), int(names_size), int(meta_size)), \
        toc_digest


def record_depth_range(rec: np.void, version: int) -> tuple[float, float]:
    """(lo, hi) the depth codes of record `rec` span (version 1: the fixed legacy range)."""
    if version == 1:
        return LEGACY_DEPTH_RANGE
    return float(rec["depth_min"]), float(rec["depth_max"])


def validate_records(r: np.ndarray, version: int, names_size: int, blob_end: int, fail: Fail) -> None:
    """Check a chunk of records: names, camera ids, sizes, finite poses, blob spans, depth fields."""
    if np.any(r["name_size"] < 1) or np.any(r["name_size"] > MAX_NAME_BYTES):
        raise fail("image name sizes out of range")
    if np.any(r["name_offset"] > names_size) or np.any(r["name_offset"] + r["name_size"] > names_size):
        raise fail("image names point outside the name table")
    if np.any(r["camera_model"] >= len(CAMERA_MODEL_IDS)) or np.any(r["reserved"] != 0):
        raise fail("unknown camera model id")
    if np.any(r["has_depth"] > 1):
        raise fail("has_depth flag must be 0 or 1")
    for kind in ("camera", "rgb"):
        _check_sides(r[f"{kind}_width"], r[f"{kind}_height"], kind, fail)
    for field in ("camera_params", "qvec", "tvec"):
        if not np.all(np.isfinite(r[field])):
            raise fail(f"non-finite values in {field}")
    with np.errstate(over="ignore", invalid="ignore"):  # huge finite values overflow to inf: rejected below
        qn = np.linalg.norm(r["qvec"], axis=1)
    if np.any(np.abs(qn - 1.0) > 1e-6):
        raise fail("pose quaternions are not unit quaternions")
    _check_blobs(r["rgb_offset"], r["rgb_nbytes"], blob_end, "RGB", fail)
    _check_pixels_per_byte(r["rgb_width"], r["rgb_height"], r["rgb_nbytes"], "RGB", fail)
    d = r[r["has_depth"] == 1]
    _check_sides(d["depth_width"], d["depth_height"], "depth", fail)
    _check_blobs(d["depth_offset"], d["depth_nbytes"], blob_end, "depth", fail)
    _check_pixels_per_byte(d["depth_width"], d["depth_height"], d["depth_nbytes"], "depth", fail)
    if not np.all(np.isin(d["depth_bits"], DEPTH_BITS_ALLOWED)):
        raise fail(f"depth bits must be one of {DEPTH_BITS_ALLOWED}")
    if version >= 2:
        lo, hi = d["depth_min"], d["depth_max"]
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo > 0) and np.all(hi > lo)):
            raise fail("depth ranges must be finite with 0 < lo < hi")
    elif np.any(d["depth_bits"] > 8):
        raise fail("format version 1 stores 7- or 8-bit depth only")
    nd = r[r["has_depth"] == 0]
    if np.any(nd["depth_nbytes"]) or np.any(nd["depth_offset"]) or np.any(nd["depth_width"]):
        raise fail("depth fields set on an image without depth")
    if version >= 2 and (np.any(nd["depth_min"]) or np.any(nd["depth_max"])):
        raise fail("depth range set on an image without depth")


def _check_sides(w: np.ndarray, h: np.ndarray, kind: str, fail: Fail) -> None:
    if np.any(w < 1) or np.any(h < 1) or np.any(w > MAX_SIDE) or np.any(h > MAX_SIDE):
        raise fail(f"{kind} sizes outside 1..{MAX_SIDE} pixels")


def _check_pixels_per_byte(w: np.ndarray, h: np.ndarray, nbytes: np.ndarray, kind: str, fail: Fail) -> None:
    # A few bytes claiming a huge image would make the decoder allocate what the file cannot justify.
    if np.any(w.astype(np.uint64) * h > np.maximum(FREE_PIXELS, nbytes * MAX_PIXELS_PER_BYTE)):
        raise fail(f"{kind} sizes too large for their blob sizes")


def _check_blobs(offset: np.ndarray, nbytes: np.ndarray, end: int, kind: str, fail: Fail) -> None:
    if np.any(offset < HEADER.size) or np.any(nbytes < 1) or np.any(nbytes > end) or np.any(offset > end):
        raise fail(f"{kind} blob offsets outside the file")
    if np.any(offset + nbytes > end):
        raise fail(f"{kind} blobs extend past the blob region (truncated or corrupted)")


def validate_meta(meta: object, num_images: int, toc_offset: int, fail: Fail) -> dict:
    """The metadata object, checked: required fields and every descriptor set's type, size and span."""
    if not isinstance(meta, dict):
        raise fail("metadata must be a JSON object")
    fields = (("preset", (str, type(None))), ("settings", dict), ("created", dict), ("descriptor_sets", dict))
    for key, kind in fields:
        if key not in meta or not isinstance(meta[key], kind):
            raise fail(f"metadata field {key!r} missing or of the wrong type")
    for name, ds in meta["descriptor_sets"].items():
        if not isinstance(ds, dict):
            raise fail(f"descriptor set {name!r} must be an object")
        dim, off, nb = ds.get("dim"), ds.get("offset"), ds.get("nbytes")
        if not all(type(v) is int for v in (dim, off, nb)) or not 1 <= dim <= MAX_DESCRIPTOR_DIM:
            raise fail(f"descriptor set {name!r}: dim/offset/nbytes must be integers (dim 1..65536)")
        if ds.get("dtype") != "float16" or not isinstance(ds.get("info", {}), dict):
            raise fail(f"descriptor set {name!r}: dtype must be float16 and info an object")
        if nb != num_images * dim * 2:
            raise fail(f"descriptor set {name!r}: {nb} bytes for {num_images} x {dim} fp16")
        if num_images and (off < HEADER.size or off + nb > toc_offset):
            raise fail(f"descriptor set {name!r} lies outside the blob region")
        if not _is_hex_digest(ds.get("blake2b")):
            raise fail(f"descriptor set {name!r}: bad checksum field")
    return meta


def _is_hex_digest(v: object) -> bool:
    if not isinstance(v, str) or len(v) != 32:
        return False
    try:
        bytes.fromhex(v)
    except ValueError:
        return False
    return True


def depth_source(meta: dict) -> str | None:
    """The depth a map (or a tile set's index) was packed with, from its meta `created.depth`: sensor, triangulate
    or fused; None when unrecorded."""
    return (meta.get("created") or {}).get("depth")
