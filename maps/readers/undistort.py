"""Pinhole views of frames whose cameras have lens distortion (the map stores pinhole images).

COLMAP's SIMPLE_RADIAL / RADIAL / OPENCV models are OpenCV's distortion polynomial with
(k1, k2, p1, p2) = (k, 0, 0, 0) / (k1, k2, 0, 0) / (k1, k2, p1, p2), and after the readers' -0.5
principal-point shift both use the same pixel-centre convention, so `cv2.remap` undistorts exactly.
The pinhole camera keeps the focal lengths and principal point (pixels that map outside the source
are black / depth 0).

`imloc pack` undistorts the mapping frames once, right after reading the dataset, so sensor,
triangulated and fused depth all see (and the builder encodes) the same pinhole frames; the builder
records what was undistorted in the map's `meta["created"]["undistorted"]` (`undistortion_record`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache

import cv2
import numpy as np
from imloc.core.geometry import Camera
from imloc.maps.readers.base import Dataset, Frame

MAX_RECORDED_CAMERAS = 16  # distinct source cameras listed in the map's record (COLMAP may give one per image)


@lru_cache(maxsize=8)
def _remap_tables(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    # Per camera, not per frame: a dataset has few cameras and the triangulation loads each image many times.
    return cv2.initUndistortRectifyMap(
        camera.K, camera.dist_coeffs, None, camera.K, (camera.width, camera.height), cv2.CV_32FC1
    )


class _UndistortedDepth:
    """Depth loader of an undistorted frame: the source frame's depth, remapped (picklable)."""

    def __init__(self, source: Frame):
        self.source = source

    def __call__(self) -> np.ndarray | None:
        depth = self.source.load_depth()
        if depth is None:
            return None
        # nearest: never blend across depth edges
        return cv2.remap(depth, *_remap_tables(self.source.camera), interpolation=cv2.INTER_NEAREST)


@dataclass
class UndistortedFrame(Frame):
    """A pinhole view of `source` (a frame with a distorted camera); pixels are remapped on load. The depth
    comes from `depth_loader` like any frame's (the source's depth remapped, until a depth estimate
    replaces it), so `dataclasses.replace(frame, depth_loader=...)` keeps working."""

    source: Frame | None = field(default=None, repr=False, compare=False)

    def load_image(self, min_side: int | None = None) -> np.ndarray:
        """The remapped image at the camera's size (the remap tables are the full camera's: `min_side` is not used)."""
        return cv2.remap(self.source.load_image(), *_remap_tables(self.source.camera), interpolation=cv2.INTER_LINEAR)


def undistort_frame(frame: Frame) -> Frame:
    """`frame` itself if its camera has no distortion, else its pinhole `UndistortedFrame`."""
    if not frame.camera.has_distortion:
        return frame
    depth = _UndistortedDepth(frame) if frame.depth_loader is not None else None
    return UndistortedFrame(frame.name, frame.image_path, frame.camera.without_distortion(), frame.R, frame.t, depth,
                            source=frame)


def undistort_dataset(dataset: Dataset) -> Dataset:
    """The dataset with every distorted frame replaced by its pinhole view."""
    return replace(
        dataset,
        mapping=[undistort_frame(f) for f in dataset.mapping],
        queries=[undistort_frame(f) for f in dataset.queries],
    )


def undistortion_record(frames: Sequence) -> dict | None:
    """What was undistorted among `frames` (the ones a map stores), as JSON for the map's metadata; None if
    nothing was: {"frames", "to", "from": {model: count}, "cameras": [{"camera", "frames"}], "cameras_not_listed"}."""
    sources = [f.source.camera for f in frames if isinstance(f, UndistortedFrame) and f.source is not None]
    if not sources:
        return None
    models: dict[str, int] = {}
    cameras: dict[Camera, int] = {}
    for cam in sources:
        models[cam.model] = models.get(cam.model, 0) + 1
        cameras[cam] = cameras.get(cam, 0) + 1
    listed = list(cameras.items())[:MAX_RECORDED_CAMERAS]
    return {
        "frames": len(sources),
        "to": "PINHOLE, same size, focal lengths and principal point (cv2 remap: RGB bilinear, depth nearest)",
        "from": dict(sorted(models.items())),
        "cameras": [{"camera": cam.to_dict(), "frames": n} for cam, n in listed],
        "cameras_not_listed": len(cameras) - len(listed),
    }
