"""Decoding a map's blobs (JPEG XL through imagecodecs): what a device needs to read a map. Encoding lives with
map packing (`imloc.maps.codecs`).

Depth is stored as log-quantised codes in lossless JPEG XL (8- or 16-bit grey):
- Each image's codes span its own depth range (lo, hi), stored in its record (format version 2). Version 1
  maps used one fixed range, LEGACY_DEPTH_RANGE = 0.25-128 m.
- Code 0 is invalid (decodes to 0.0).
- With `bits` b, valid codes are 1..2^b-1 spread uniformly over log(lo)..log(hi); code c decodes to
  exp(log(lo) + (c - 1) * step).
"""

from __future__ import annotations

import imagecodecs
import numpy as np
from imloc.core.errors import InputError, MapFormatError

DEPTH_MIN = 0.25  # metres: the fixed range of format version 1 maps
DEPTH_MAX = 128.0
LEGACY_DEPTH_RANGE = (DEPTH_MIN, DEPTH_MAX)
DEPTH_BITS_ALLOWED = (7, 8, 16)


def stored_size(width: int, height: int, longest: int) -> tuple[int, int]:
    """(w, h) of an image of `width` x `height` resized so its longest side is `longest`: the size the map stores
    at a preset's side. Images already smaller are kept at their size (never upscaled)."""
    if longest < 1:
        raise InputError(f"image size must be positive, got {longest}")
    scale = min(1.0, longest / max(width, height))
    return max(1, round(width * scale)), max(1, round(height * scale))


def decode_rgb(blob: bytes | memoryview, width: int, height: int) -> np.ndarray:
    """JPEG XL bytes -> uint8 HxWx3; the output is allocated from the expected size, never from the
    blob's own header, and any mismatch is a MapFormatError."""
    out = np.empty((height, width, 3), np.uint8)
    try:
        imagecodecs.jpegxl_decode(blob, out=out, numthreads=1)
    except (ValueError, RuntimeError) as e:
        raise MapFormatError(f"undecodable RGB blob ({width}x{height}): {e}") from None
    return out


def check_depth_range(depth_range: tuple[float, float]) -> tuple[float, float]:
    """(lo, hi) as floats, or an InputError unless finite with 0 < lo < hi."""
    lo, hi = (float(v) for v in depth_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo and hi > lo):
        raise InputError(f"depth range must be finite with 0 < lo < hi, got {depth_range}")
    return lo, hi


def log_step(bits: int, depth_range: tuple[float, float]) -> tuple[float, float, int]:
    """(log lo, log step between codes, number of valid codes) of `bits`-bit codes over `depth_range`."""
    levels = code_levels(bits)
    lo, hi = check_depth_range(depth_range)
    return np.log(lo), (np.log(hi) - np.log(lo)) / (levels - 1), levels


def dequantize_depth(codes: np.ndarray, bits: int = 8, depth_range: tuple[float, float] = LEGACY_DEPTH_RANGE
                     ) -> np.ndarray:
    """codes -> float32 metres, 0.0 where the code is 0."""
    log_lo, step, levels = log_step(bits, depth_range)
    table = np.zeros(levels + 1, np.float32)
    table[1:] = np.exp(log_lo + np.arange(levels) * step)
    return table[codes]


def decode_depth(blob: bytes | memoryview, width: int, height: int, bits: int = 8,
                 depth_range: tuple[float, float] = LEGACY_DEPTH_RANGE) -> np.ndarray:
    """Lossless JPEG XL codes -> float32 metres HxW (0.0 = invalid)."""
    codes = np.empty((height, width), code_dtype(bits))
    try:
        imagecodecs.jpegxl_decode(blob, out=codes, numthreads=1)
    except (ValueError, RuntimeError) as e:
        raise MapFormatError(f"undecodable depth blob ({width}x{height}): {e}") from None
    if codes.max(initial=0) > code_levels(bits):
        raise MapFormatError(f"depth codes exceed {bits}-bit range")
    return dequantize_depth(codes, bits, depth_range)


def code_dtype(bits: int) -> type:
    """The array type of `bits`-bit depth codes."""
    return np.uint16 if bits > 8 else np.uint8


def code_levels(bits: int) -> int:
    """Valid codes (1..levels) of `bits`-bit depth; InputError for a bit count the format does not store."""
    if bits not in DEPTH_BITS_ALLOWED:
        raise InputError(f"depth bits must be one of {DEPTH_BITS_ALLOWED}, got {bits}")
    return (1 << bits) - 1
