"""Pinhole views of frames whose cameras have lens distortion (the map stores pinhole images).

COLMAP's SIMPLE_RADIAL / RADIAL / OPENCV models are OpenCV's distortion polynomial with
(k1, k2, p1, p2) = (k, 0, 0, 0) / (k1, k2, 0, 0) / (k1, k2, p1, p2), and after the readers' -0.5
principal-point shift both use the same pixel-centre convention, so `cv2.remap` undistorts exactly.
The pinhole camera keeps the focal lengths and principal point (pixels that map outside the source
are black / depth 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from imloc.maps.geometry import Camera

from .base import Dataset, Frame


def distortion_coefficients(camera: Camera) -> np.ndarray:
    p = camera.params
    if camera.model == "SIMPLE_RADIAL":
        return np.array([p[3], 0, 0, 0], dtype=np.float64)
    if camera.model == "RADIAL":
        return np.array([p[3], p[4], 0, 0], dtype=np.float64)
    if camera.model == "OPENCV":
        return np.array(p[4:8], dtype=np.float64)
    return np.zeros(4)


def pinhole(camera: Camera) -> Camera:
    """The distortion-free camera with the same size, focal lengths and principal point."""
    K = camera.K
    return Camera("PINHOLE", camera.width, camera.height, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


@dataclass
class UndistortedFrame(Frame):
    """A pinhole view of `source` (a frame with a distorted camera); pixels are remapped on load."""

    source: Frame | None = field(default=None, repr=False, compare=False)

    def _maps(self) -> tuple[np.ndarray, np.ndarray]:
        cam = self.source.camera
        return cv2.initUndistortRectifyMap(
            cam.K, distortion_coefficients(cam), None, cam.K, (cam.width, cam.height), cv2.CV_32FC1
        )

    def load_image(self) -> np.ndarray:
        return cv2.remap(self.source.load_image(), *self._maps(), interpolation=cv2.INTER_LINEAR)

    def load_depth(self) -> np.ndarray | None:
        depth = self.source.load_depth()
        if depth is None:
            return None
        return cv2.remap(depth, *self._maps(), interpolation=cv2.INTER_NEAREST)  # never blend across depth edges


def undistort_frame(frame: Frame) -> Frame:
    """`frame` itself if its camera has no distortion, else its pinhole `UndistortedFrame`."""
    if not frame.camera.has_distortion:
        return frame
    return UndistortedFrame(
        frame.name, frame.image_path, pinhole(frame.camera), frame.R, frame.t, frame.depth_loader, source=frame
    )


def undistort_dataset(dataset: Dataset) -> Dataset:
    """The dataset with every distorted frame replaced by its pinhole view."""
    return replace(
        dataset,
        mapping=[undistort_frame(f) for f in dataset.mapping],
        queries=[undistort_frame(f) for f in dataset.queries],
    )
