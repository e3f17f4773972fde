"""Encoding a map's RGB and depth (JPEG XL through imagecodecs), for map packing; decoding is the device's
(`imloc.runtime.mapfile.codecs`, the same code tables).

RGB: Lanczos resize so that the longest side equals the preset size (aspect preserved, never
upscaled), then lossy JPEG XL at a quality (libjxl's quality scale, mapped to a butteraugli
distance by `JxlEncoderDistanceFromQuality`).

Depth: metres -> log-quantised codes -> lossless JPEG XL (8- or 16-bit grey).
- Each image's codes span its own depth range (lo, hi), stored in its record (format version 2):
  `depth_range_of` takes the valid depths' min and max, so nothing is clipped, any unit works and the
  step adapts to the scene (an object at 0.5 m gets ~0.1 % steps instead of the fixed range's 2.5 %).
  Version 1 maps used one fixed range, LEGACY_DEPTH_RANGE = 0.25-128 m, clipping depths outside it.
- 0, negative, NaN and inf are invalid and get code 0.
- With `bits` b, valid codes are 1..2^b-1 spread uniformly over log(lo)..log(hi); code c decodes to
  exp(log(lo) + (c - 1) * step). Rounding to the nearest code gives a relative error of at most
  exp(step / 2) - 1: 1.24 % at 8 bits over the legacy range.
"""

from __future__ import annotations

import imagecodecs
import numpy as np
from imloc.core.errors import InputError
from imloc.runtime.mapfile.codecs import (
    DEPTH_BITS_ALLOWED,  # noqa: F401  (presets and `imloc pack` read it here)
    LEGACY_DEPTH_RANGE,
    code_dtype,
    log_step,
    stored_size,
)

MIN_RANGE_RATIO = 1.001  # hi / lo of a flat depth map, so the log step stays positive
RGB_EFFORT = 3  # libjxl effort: faster than the default 5, no larger at our sizes (RESULTS "Figures from comments")
DEPTH_EFFORT = 2  # lossless effort: smaller than 1 and as fast; 5 saves a little more at far more time (same)


def resize_rgb(image: np.ndarray, longest: int, full_size: tuple[int, int] | None = None) -> np.ndarray:
    """uint8 HxWx3 -> uint8 hxwx3 with max(h, w) == longest (Lanczos; no upscaling). `full_size`: the (w, h) the
    image stands for when it was decoded reduced; the stored size follows from it, as for the full image."""
    import cv2

    h, w = image.shape[:2]
    tw, th = stored_size(*(full_size or (w, h)), longest)
    if (tw, th) == (w, h):
        return np.ascontiguousarray(image)
    return cv2.resize(image, (tw, th), interpolation=cv2.INTER_LANCZOS4)


def encode_rgb(image: np.ndarray, quality: int, effort: int = RGB_EFFORT) -> bytes:
    """uint8 HxWx3 RGB -> JPEG XL bytes at `quality` (1..100, lossy)."""
    image = _check_rgb(image)
    if not 1 <= int(quality) <= 100:
        raise InputError(f"JPEG XL quality must be in 1..100, got {quality}")
    return bytes(imagecodecs.jpegxl_encode(image, level=int(quality), effort=effort, lossless=False, numthreads=1))


def depth_range_of(depth: np.ndarray) -> tuple[float, float]:
    """(lo, hi) of an image's valid depths, as float32 values with lo <= every depth <= hi (the stored
    range); the legacy range for an image without valid depth."""
    d = np.asarray(depth, dtype=np.float32)
    valid = d[np.isfinite(d) & (d > 0)]
    if valid.size == 0:
        return LEGACY_DEPTH_RANGE
    lo, hi = np.float32(valid.min()), np.float32(valid.max())
    hi = max(hi, np.float32(lo * MIN_RANGE_RATIO))
    return float(lo), float(hi)


def stored_depth_range(depth: np.ndarray, mode: str) -> tuple[float, float]:
    """The range a map stores for this (already downsized) depth: its own ("image") or the v1 one ("fixed")."""
    if mode not in ("image", "fixed"):
        raise InputError(f"depth range mode must be 'image' or 'fixed', got {mode!r}")
    return depth_range_of(depth) if mode == "image" else LEGACY_DEPTH_RANGE


def quantize_depth(depth: np.ndarray, bits: int = 8, depth_range: tuple[float, float] = LEGACY_DEPTH_RANGE
                   ) -> np.ndarray:
    """float metres HxW -> codes (uint8, uint16 at 16 bits; 0 = invalid, 1..2^bits-1 log-spaced over the range,
    depths outside it clipped)."""
    log_lo, step, levels = log_step(bits, depth_range)
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    logd = np.log(np.where(valid, d, 1.0))
    codes = np.clip(1 + np.rint((logd - log_lo) / step), 1, levels)
    return np.where(valid, codes, 0).astype(code_dtype(bits))


def encode_depth(depth: np.ndarray, bits: int = 8, depth_range: tuple[float, float] = LEGACY_DEPTH_RANGE) -> bytes:
    """float32 metres HxW -> lossless JPEG XL of the log codes."""
    if depth.ndim != 2:
        raise InputError(f"depth must be HxW, got shape {depth.shape}")
    codes = quantize_depth(depth, bits, depth_range)
    return bytes(imagecodecs.jpegxl_encode(codes, level=101, effort=DEPTH_EFFORT, lossless=True, numthreads=1))


def resize_depth(
    depth: np.ndarray,
    width: int,
    height: int,
    min_valid_fraction: float = 0.5,
    max_relative_spread: float = 0.1,
) -> np.ndarray:
    """Validity-aware downsampling of float metres HxW to `height` x `width`.

    Each target pixel covers a cell of source pixels; it gets the median of the cell's valid depths,
    or 0 (invalid) when fewer than `min_valid_fraction` of the cell is valid or the valid depths
    spread more than `max_relative_spread` of their median (the cell straddles a depth
    discontinuity, where any single value would be a point floating between two surfaces). The
    runtime's bilinear lookup drops matches next to invalid pixels, so no mixed depth leaks through.
    """
    d = np.asarray(depth, dtype=np.float32)
    h0, w0 = d.shape
    if width > w0 or height > h0:
        raise InputError(f"depth resize only downsamples: {w0}x{h0} -> {width}x{height}")
    valid = np.isfinite(d) & (d > 0)
    d = np.where(valid, d, np.nan)
    if (width, height) == (w0, h0):
        return np.nan_to_num(d, nan=0.0).astype(np.float32)
    rows = cell_index(h0, height)  # [height, ky]
    cols = cell_index(w0, width)  # [width, kx]
    cells = d[rows[:, :, None, None], cols[None, None, :, :]]  # [height, ky, width, kx]
    cells = cells.transpose(0, 2, 1, 3).reshape(height, width, -1)
    # Padding entries of short cells were set to index -1: mask them out of the cell.
    pad = (rows[:, None, :, None] < 0) | (cols[None, :, None, :] < 0)
    cells = np.where(pad.reshape(height, width, -1), np.nan, cells)
    n_cell = (~pad).reshape(height, width, -1).sum(-1)
    # Sorting puts NaN last, so the valid depths of a cell are its first n_valid entries.
    cells = np.sort(cells, axis=-1)
    n_valid = np.isfinite(cells).sum(-1)
    lo = np.maximum(n_valid - 1, 0)[..., None]
    first = cells[..., :1]
    last = np.take_along_axis(cells, lo, -1)
    med = 0.5 * (np.take_along_axis(cells, lo // 2, -1) + np.take_along_axis(cells, n_valid[..., None] // 2, -1))
    med = np.where(n_valid[..., None] % 2 == 1, np.take_along_axis(cells, lo // 2, -1), med)[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        spread = (last - first)[..., 0] / med
    ok = (n_valid >= min_valid_fraction * n_cell) & (n_valid > 0) & (spread <= max_relative_spread)
    return np.where(ok, med, 0.0).astype(np.float32)


def cell_index(n_src: int, n_dst: int) -> np.ndarray:
    """Source indices per target cell [n_dst, k] (k = the largest cell), -1 where a cell is shorter."""
    edges = np.floor(np.arange(n_dst + 1) * n_src / n_dst).astype(np.int64)
    start, stop = edges[:-1], np.maximum(edges[1:], edges[:-1] + 1)
    k = int((stop - start).max())
    idx = start[:, None] + np.arange(k)[None, :]
    return np.where(idx < stop[:, None], idx, -1)


def _check_rgb(image: np.ndarray) -> np.ndarray:
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
        desc = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise InputError(f"RGB image must be uint8 HxWx3, got {desc}")
    return np.ascontiguousarray(image)
