"""EXIF, read with Pillow: orientation (one rule for map and query images) and intrinsics of one's own photos.

Orientation: every image file is used as it is displayed, i.e. with its EXIF orientation applied; map
frames (`readers.base.read_rgb`) and queries (`runtime.images.read_image`) both call `apply_orientation`,
and `readers.base.image_size` reports the displayed size. Intrinsics: `camera_from_exif` gives a PINHOLE
camera of the displayed image, from the focal length and the focal-plane resolution (exact) or the 35 mm
equivalent focal length (rounded to 1 mm by the format); the principal point is the image centre.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from imloc.core.errors import InputError
from imloc.core.geometry import Camera

ORIENTATION = 0x0112  # IFD0
EXIF_IFD = 0x8769
FOCAL_LENGTH = 0x920A  # mm, in the Exif IFD
FOCAL_LENGTH_35MM = 0xA405
FOCAL_PLANE_X_RES = 0xA20E  # pixels per FocalPlaneResolutionUnit on the sensor, of the image as recorded
FOCAL_PLANE_UNIT = 0xA210  # 2 inch (the default), 3 cm, 4 mm, 5 um
PIXEL_X_DIMENSION = 0xA002  # the recorded image width: scales the focal-plane resolution of a resized copy
MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}
FULL_FRAME_DIAGONAL_MM = float(np.hypot(36.0, 24.0))  # "35 mm equivalent" compares diagonals


def _exif(path: Path):
    """Pillow's Exif of `path`, or None when Pillow cannot open the file (then it has no EXIF we can use)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.getexif()
    except (UnidentifiedImageError, OSError, ValueError):
        return None


def exif_orientation(path: str | os.PathLike) -> int:
    """EXIF orientation 1..8 of an image file (1, as stored, when there is none or it is invalid)."""
    exif = _exif(Path(path))
    value = exif.get(ORIENTATION, 1) if exif is not None else 1
    return int(value) if value in range(1, 9) else 1


def apply_orientation(image: np.ndarray, orientation: int) -> np.ndarray:
    """The image as displayed: `H x W (x C)` as stored -> rotated/mirrored per EXIF `orientation` (1..8)."""
    ops = {
        1: lambda a: a,
        2: lambda a: a[:, ::-1],  # mirrored left-right
        3: lambda a: a[::-1, ::-1],  # 180 deg
        4: lambda a: a[::-1],  # mirrored top-bottom
        5: lambda a: a.swapaxes(0, 1),  # transpose
        6: lambda a: np.rot90(a, -1),  # stored 90 deg counter-clockwise: rotate clockwise
        7: lambda a: a.swapaxes(0, 1)[::-1, ::-1],  # transverse
        8: lambda a: np.rot90(a, 1),
    }
    return np.ascontiguousarray(ops.get(orientation, ops[1])(image))


def displayed_size(size: tuple[int, int], orientation: int) -> tuple[int, int]:
    """(w, h) after `apply_orientation`: orientations 5-8 swap the sides."""
    return (size[1], size[0]) if orientation in (5, 6, 7, 8) else size


def _float(value) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if np.isfinite(v) and v > 0 else None


def focal_from_exif(exif, width: int, height: int) -> float | None:
    """Focal length in pixels of the displayed `width x height` image, or None without usable tags."""
    if exif is None:
        return None
    tags = exif.get_ifd(EXIF_IFD)
    focal_mm, res = _float(tags.get(FOCAL_LENGTH)), _float(tags.get(FOCAL_PLANE_X_RES))
    if focal_mm is not None and res is not None:
        px_per_mm = res / MM_PER_UNIT.get(int(tags.get(FOCAL_PLANE_UNIT, 2)), 25.4)
        recorded = _float(tags.get(PIXEL_X_DIMENSION))
        long_side = max(width, height)  # the X resolution is along the sensor's long side (landscape as recorded)
        scale = long_side / recorded if recorded is not None else 1.0
        return focal_mm * px_per_mm * scale
    f35 = _float(tags.get(FOCAL_LENGTH_35MM))
    if f35 is not None:
        return f35 * float(np.hypot(width, height)) / FULL_FRAME_DIAGONAL_MM
    return None


def camera_from_exif(path: str | os.PathLike, width: int, height: int) -> Camera:
    """PINHOLE camera of the displayed image `width x height` at `path`, from its EXIF (InputError without)."""
    focal = focal_from_exif(_exif(Path(path)), width, height)
    if focal is None:
        raise InputError(f"{path}: no intrinsics: EXIF has neither FocalLengthIn35mmFilm nor FocalLength with "
                         "FocalPlaneXResolution; give them in a query list (--queries)")
    return Camera("PINHOLE", width, height, (focal, focal, (width - 1) / 2, (height - 1) / 2))
