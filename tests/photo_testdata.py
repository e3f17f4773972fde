"""Writing "one's own photo": a frame as a JPEG stored rotated, with an EXIF orientation tag and focal length."""

from pathlib import Path

import numpy as np
from imloc.runtime.exif import (
    EXIF_IFD,
    FOCAL_LENGTH,
    FOCAL_LENGTH_35MM,
    FOCAL_PLANE_UNIT,
    FOCAL_PLANE_X_RES,
    ORIENTATION,
)

# stored pixels for each orientation tag, such that applying the tag gives the upright image back
STORE = {1: lambda a: a, 3: lambda a: a[::-1, ::-1], 6: lambda a: np.rot90(a, 1), 8: lambda a: np.rot90(a, -1)}


def write_photo(path: Path, rgb: np.ndarray, focal_px: float | None, orientation: int = 6,
                focal_35mm: int | None = None) -> Path:
    """`rgb` (upright) as a JPEG whose stored pixels are rotated per `orientation`, with FocalLength and
    FocalPlaneXResolution giving `focal_px` (None: no focal tags, or only `focal_35mm`)."""
    from PIL import Image
    from PIL.TiffImagePlugin import IFDRational

    exif = Image.Exif()
    exif[ORIENTATION] = orientation
    tags = exif.get_ifd(EXIF_IFD)
    if focal_px is not None:
        tags[FOCAL_LENGTH] = IFDRational(round(focal_px * 100), 1000)  # f_px / 10 mm at 10 px per mm
        tags[FOCAL_PLANE_X_RES] = IFDRational(100, 1)  # px per cm
        tags[FOCAL_PLANE_UNIT] = 3
    if focal_35mm is not None:
        tags[FOCAL_LENGTH_35MM] = focal_35mm
    Image.fromarray(np.ascontiguousarray(STORE[orientation](rgb))).save(path, exif=exif, quality=95)
    return path
