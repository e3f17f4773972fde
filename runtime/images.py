"""Query images: loading, validation and resizing, with a clear `InputError` for anything unusable.

Images are used as displayed (EXIF orientation applied, as for map frames: `imloc.runtime.imagefile`).
Accepted: 8- or 16-bit, grayscale, RGB or RGBA images (converted to uint8 RGB). Refused: unreadable or
empty files, images smaller than `min_size` pixels on a side, images whose header announces more than
`max_pixels` pixels (refused before decoding, so a huge file cannot exhaust memory), float images.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from imloc.core.config import merge_conf
from imloc.core.errors import InputError
from imloc.core.geometry import Camera
from imloc.runtime.exif import camera_from_exif
from imloc.runtime.imagefile import read_displayed, stored_image_size

default_conf = {
    "min_size": 16,  # smaller images carry no usable features
    "max_pixels": 100_000_000,  # refuse before decoding: 100 MP RGB is already 300 MB
}


def read_image(path: str | os.PathLike, max_pixels: int = default_conf["max_pixels"],
               min_side: int | None = None) -> np.ndarray:
    """Read an image file as uint8 RGB `H x W x 3`; grayscale and 16-bit images are converted. `min_side`: the
    longest side the caller needs; a JPEG is decoded smaller where that still holds (`read_query` also scales the
    camera; this returns the image alone, as displayed at whatever size it was decoded)."""
    return _decode(Path(path), max_pixels, min_side)[0]


def read_query(path: str | os.PathLike, camera: Camera | None = None,
               max_pixels: int = default_conf["max_pixels"], min_side: int | None = None) -> tuple[np.ndarray, Camera]:
    """(image, camera) of a query file; without `camera`, intrinsics from its EXIF (InputError when it has none).
    `camera` describes the file at its full size. With `min_side` (the localizer's working side, `Localizer.
    query_side`) a large JPEG is decoded reduced (`imloc.runtime.imagefile`) and the camera scaled to match, so a
    12 MP photo never exists at full size."""
    path = Path(path)
    image, r = _decode(path, max_pixels, min_side)
    full_w, full_h = image.shape[1] * r, image.shape[0] * r
    if camera is None:
        camera = camera_from_exif(path, full_w, full_h)
    if r > 1:
        check_camera_size(camera, full_w, full_h)
        camera = camera.scaled(image.shape[1], image.shape[0], keep_distortion=True)
    return image, camera


def _decode(path: Path, max_pixels: int, min_side: int | None) -> tuple[np.ndarray, int]:
    if not path.is_file():
        what = "is a folder, not an image file" if path.is_dir() else "not found"
        raise InputError(f"query image {what}: {path}")
    if path.stat().st_size == 0:
        raise InputError(f"query image is an empty file: {path}")
    stored = _check_header_size(path, max_pixels)
    image, r = read_displayed(path, min_side, cv2.IMREAD_UNCHANGED, stored)
    if image is None:
        raise InputError(f"cannot decode query image (not an image, truncated or unsupported format): {path}")
    if image.ndim == 3 and image.shape[2] in (3, 4):  # OpenCV decodes to BGR(A)
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    # as displayed, the rule map frames follow (imloc.runtime.imagefile): a portrait phone photo goes in upright
    return to_rgb8(image, name=str(path)), r


def _check_header_size(path: Path, max_pixels: int) -> tuple[int, int] | None:
    """The stored (w, h) from the header alone (None: not a format Pillow knows; OpenCV gets to try, with its own
    pixel limit), so that a decompression bomb is refused cheaply."""
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = None  # we apply our own limit below, with a clearer message
    size = stored_image_size(path)
    if size is not None and size[0] * size[1] > max_pixels:
        w, h = size
        raise InputError(f"query image {path} is {w}x{h} = {w * h / 1e6:.0f} MP, above the limit of "
                         f"{max_pixels / 1e6:.0f} MP; downscale it first")
    return size


def to_rgb8(image: np.ndarray, name: str = "query image") -> np.ndarray:
    """Validate an in-memory image and convert it to contiguous uint8 RGB `H x W x 3`.

    Grayscale `H x W` or `H x W x 1` is replicated to 3 channels, RGBA drops alpha, uint16 is scaled
    by 1/257 (full range to full range). Float, bool and other layouts raise `InputError`.
    """
    if not isinstance(image, np.ndarray):
        raise InputError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise InputError(f"{name} must be H x W (gray), H x W x 3 (RGB) or H x W x 4 (RGBA), got shape {image.shape}")
    image = image[..., :3]
    if image.dtype == np.uint16:
        image = ((image.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise InputError(f"{name} must be uint8 or uint16, got {image.dtype}")
    if image.size == 0:
        raise InputError(f"{name} is empty (shape {image.shape})")
    return np.ascontiguousarray(image)


def check_image(image: np.ndarray, conf: dict | None = None, name: str = "query image") -> np.ndarray:
    """`to_rgb8` plus the size limits of `conf` (keys of `default_conf`)."""
    conf = merge_conf(default_conf, conf, "image", name="image")
    image = to_rgb8(image, name)
    h, w = image.shape[:2]
    if min(h, w) < conf["min_size"]:
        raise InputError(f"{name} is {w}x{h}: too small to localize (min {conf['min_size']} px per side)")
    if h * w > conf["max_pixels"]:
        raise InputError(f"{name} is {w}x{h}, above the limit of {conf['max_pixels'] / 1e6:.0f} MP")
    return image


def check_camera(camera: Camera, image: np.ndarray) -> None:
    """The camera must describe this image: same size (intrinsics of another size silently give wrong poses)."""
    check_camera_size(camera, image.shape[1], image.shape[0])


def check_camera_size(camera: Camera, w: int, h: int) -> None:
    """`check_camera` for an image of `w` x `h`."""
    if not isinstance(camera, Camera):
        raise InputError(f"camera must be an imloc.core.geometry.Camera, got {type(camera).__name__}")
    if (camera.width, camera.height) != (w, h):
        raise InputError(
            f"camera is {camera.width}x{camera.height} but the image is {w}x{h}; "
            "give the intrinsics of the image as passed (Camera.scaled rescales them)"
        )


def resize_with_camera(image: np.ndarray, camera: Camera, width: int, height: int) -> tuple[np.ndarray, Camera]:
    """The image resized to `width` x `height` (`resize_image`) and its camera (pixel-centre convention; a distorted
    camera keeps its coefficients, which act on normalised coordinates and are undistorted at RANSAC)."""
    if image.shape[1::-1] == (width, height):
        return image, camera
    return resize_image(image, width, height), camera.scaled(width, height, keep_distortion=True)


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize uint8 RGB to (width, height): area filter to shrink, cubic to enlarge."""
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    interp = cv2.INTER_AREA if width * height < w * h else cv2.INTER_CUBIC
    return cv2.resize(image, (width, height), interpolation=interp)


def to_tensor(image: np.ndarray) -> np.ndarray:
    """uint8 RGB `H x W x 3` -> float32 `[1, 3, H, W]` in [0, 1] (the ONNX image input contract)."""
    return np.ascontiguousarray(image.transpose(2, 0, 1)[None], dtype=np.float32) * np.float32(1.0 / 255.0)
