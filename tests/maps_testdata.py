"""Small synthetic posed RGB-D frames for the map tests (helpers, not tests)."""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from imloc.core.geometry import Camera
from imloc.runtime.mapfile.format import HEADER, RECORD, digest


@dataclass
class SynthFrame:
    """Quacks like a readers `Frame`: name, camera, R, t, load_image(), load_depth()."""

    name: str
    camera: Camera
    R: np.ndarray
    t: np.ndarray
    image: np.ndarray = field(repr=False)
    depth: np.ndarray | None = field(repr=False)

    def load_image(self) -> np.ndarray:
        return self.image

    def load_depth(self) -> np.ndarray | None:
        return self.depth


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def make_frames(n: int = 6, width: int = 64, height: int = 48, seed: int = 0, depth: bool = True) -> list[SynthFrame]:
    """Textured images (blurred noise, matchable-looking) and piecewise-planar depth with holes."""
    rng = np.random.default_rng(seed)
    camera = Camera("PINHOLE", width, height, (0.9 * width, 0.9 * width, (width - 1) / 2, (height - 1) / 2))
    frames = []
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    for i in range(n):
        noise = rng.random((height, width, 3)).astype(np.float32)
        image = cv2.GaussianBlur(noise, (0, 0), 1.5)
        image = np.clip((image - image.min()) / (np.ptp(image) + 1e-6) * 255, 0, 255).astype(np.uint8)
        d = None
        if depth:
            d = (1.0 + 0.02 * xx + 0.01 * yy + i * 0.1).astype(np.float32)
            d[:, : width // 3] *= 2.0  # a depth discontinuity
            d[rng.random((height, width)) < 0.05] = 0.0  # sensor holes
        frames.append(SynthFrame(f"seq/frame-{i:04d}", camera, random_rotation(rng), rng.normal(size=3), image, d))
    return frames


def rewrite_toc(path: Path, edit_records=None, edit_names=None, edit_meta=None) -> None:
    """Edit a map's TOC sections in place and re-seal it (digest + header crc), to test the loader's
    field validation behind the checksums. Each edit_* takes and returns the section's bytes/array."""
    data = bytearray(Path(path).read_bytes())
    f = list(HEADER.unpack_from(data))
    toc_offset, rec_size, names_size, meta_size = f[4], f[5], f[6], f[7]
    records = np.frombuffer(bytes(data[toc_offset : toc_offset + rec_size]), RECORD).copy()
    names = bytes(data[toc_offset + rec_size : toc_offset + rec_size + names_size])
    meta = bytes(data[toc_offset + rec_size + names_size : toc_offset + rec_size + names_size + meta_size])
    if edit_records:
        records = edit_records(records)
    if edit_names:
        names = edit_names(names)
    if edit_meta:
        meta = edit_meta(meta)
    toc = records.tobytes() + names + meta
    f[3], f[5], f[6], f[7] = len(records), records.nbytes, len(names), len(meta)
    f[10] = digest(toc)
    head = HEADER.pack(*f)
    head = head[:-4] + struct.pack("<I", zlib.crc32(head[:-4]))
    Path(path).write_bytes(head + bytes(data[HEADER.size : toc_offset]) + toc)
