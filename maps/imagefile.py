"""Decoding image files as displayed, at the size the caller needs: one rule for map frames and queries.

A camera's 12 MP JPEG is reduced once, inside the decoder: libjpeg's DCT scaling decodes at 1/2, 1/4 or 1/8 of
the size (OpenCV's `IMREAD_REDUCED_*`) for a fraction of the full decode's time and memory, so the full-size
pixels never exist. A reduction is used only when it divides both sides exactly: the decoded image is then exactly
the full image scaled by 1/r (pixel centres at (x + 0.5) / r - 0.5), and `Camera.scaled` gives its intrinsics
without approximation. Other formats decode at full size. EXIF orientation is applied after decoding
(`imloc.maps.exif`), so the result is the image as displayed.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from imloc.maps.exif import apply_orientation, exif_orientation

REDUCTIONS = (8, 4, 2)  # DCT scale denominators libjpeg decodes at
_REDUCED_FLAGS = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
_JPEG_MAGIC = b"\xff\xd8\xff"


def jpeg_reduction(width: int, height: int, min_side: int | None) -> int:
    """The largest DCT reduction r (1, 2, 4 or 8) that divides both stored sides and keeps the longest side at
    least `min_side` (None: 1, full size)."""
    if not min_side:
        return 1
    for r in REDUCTIONS:
        if width % r == 0 and height % r == 0 and max(width, height) // r >= min_side:
            return r
    return 1


def decode_image(data: np.ndarray, stored_size: tuple[int, int] | None, min_side: int | None = None,
                 flags: int = cv2.IMREAD_COLOR) -> tuple[np.ndarray | None, int]:
    """(image as OpenCV decodes it (BGR, None when undecodable), reduction r) of encoded bytes `data` [N] uint8.
    A JPEG whose `stored_size` (w, h, from its header) allows it is decoded at 1/r with its longest side still
    at least `min_side`; `flags` apply to every other case."""
    r = 1
    if stored_size is not None and bytes(data[:3]) == _JPEG_MAGIC:
        r = jpeg_reduction(*stored_size, min_side)
    if r > 1:
        image = cv2.imdecode(data, _REDUCED_FLAGS[r] | cv2.IMREAD_IGNORE_ORIENTATION)
        if image is not None and image.shape[1::-1] == (stored_size[0] // r, stored_size[1] // r):
            return image, r
    return cv2.imdecode(data, flags | cv2.IMREAD_IGNORE_ORIENTATION), 1


def stored_image_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(w, h) of an image file as stored (before EXIF orientation), from its header; None if Pillow cannot tell."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return im.size
    except Exception:  # any unreadable header: the decoder reports the file
        return None


def read_displayed(path: str | os.PathLike, min_side: int | None = None, flags: int = cv2.IMREAD_COLOR,
                   stored_size: tuple[int, int] | None = None) -> tuple[np.ndarray | None, int]:
    """(image as displayed, OpenCV channel order; None when undecodable, reduction r) of an image file, reduced at
    decode where the format allows it (see `decode_image`). `stored_size`: the header's (w, h), when known."""
    path = Path(path)
    data = np.fromfile(str(path), dtype=np.uint8)
    if min_side and stored_size is None:
        stored_size = stored_image_size(path)
    image, r = decode_image(data, stored_size, min_side, flags)
    if image is None:
        return None, r
    return apply_orientation(image, exif_orientation(path)), r
