"""Fused map depth: multi-view triangulated depth where it exists, registered sensor depth elsewhere.

Why: on 7-Scenes redkitchen the Kinect depth, registered to the colour camera, disagrees with the depth that
the colour images and the map poses imply (triangulation from the map images), by a few percent per pixel and an
image-dependent scale (RESULTS "Figures from comments"). Localizing queries with
points from the triangulated depth puts them closer to the poses (their pseudo ground truth comes from the
same tracking), but triangulation leaves holes (pixels no other view matches), which cost recall on sparse maps.
Taking the triangulated value where there is one and the sensor's elsewhere keeps both: the full map's median
error drops on s25, s50 and s10 with the same matches (RESULTS "Figures from comments").
Torch-free: the estimated frames come from `imloc.maps.depth.triangulated_frames`, on the stored grid; fusing
happens at the sensor's pixels (the builder then downsizes the fused depth to whichever grid the map stores, as
for sensor depth), so the estimate is first spread over the pixels each of its cells stands for.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from imloc.core.errors import DatasetError, InputError
from imloc.maps import codecs
from imloc.maps.builder import GridDepth


def _owners(n_src: int, n_dst: int) -> np.ndarray:
    """[n_src] the cell of `codecs.resize_depth`'s partition (n_src -> n_dst) that holds each source index."""
    cells = codecs.cell_index(n_src, n_dst)  # the builder's own cells: spreading and downsizing agree
    owner = np.zeros(n_src, np.int64)
    owner[cells[cells >= 0]] = np.nonzero(cells >= 0)[0]
    return owner


def grid_to_pixels(grid: np.ndarray, width: int, height: int) -> np.ndarray:
    """float32 [h, w] stored-grid depth -> [height, width]: each cell over the camera pixels that the builder's
    downsizing folds into it, so downsizing the result to the grid gives `grid` back exactly."""
    gh, gw = grid.shape
    if gw > width or gh > height:
        raise InputError(f"depth grid {gw}x{gh} is larger than its camera {width}x{height}")
    rows, cols = _owners(height, gh), _owners(width, gw)
    return np.ascontiguousarray(grid[rows[:, None], cols[None, :]], dtype=np.float32)


def fuse_depth(estimated: np.ndarray, sensor: np.ndarray | None) -> np.ndarray:
    """float32 HxW: `estimated` where it is valid (finite, > 0), else `sensor` (0 = invalid in both)."""
    est = np.asarray(estimated, dtype=np.float32)
    if est.ndim != 2:
        raise InputError(f"estimated depth must be HxW, got shape {est.shape}")
    est_ok = np.isfinite(est) & (est > 0)
    if sensor is None:
        return np.where(est_ok, est, 0).astype(np.float32)
    sen = np.asarray(sensor, dtype=np.float32)
    if sen.shape != est.shape:
        raise InputError(f"sensor depth {sen.shape} and estimated depth {est.shape} differ in size")
    sen_ok = np.isfinite(sen) & (sen > 0)
    return np.where(est_ok, est, np.where(sen_ok, sen, 0)).astype(np.float32)


class FusedDepth:
    """Depth loader of one frame: `fuse_depth(estimated(), sensor())` at the camera's `width` x `height` pixels
    (an estimate on a coarser grid is spread over them first: `grid_to_pixels`)."""

    def __init__(self, name: str, estimated, sensor, width: int, height: int):
        self.name, self.estimated, self.sensor, self.width, self.height = name, estimated, sensor, width, height

    def __call__(self) -> np.ndarray:
        est = self.estimated()
        if est is None:
            raise DatasetError(f"map frame {self.name} has no estimated depth to fuse")
        if est.shape != (self.height, self.width):
            est = grid_to_pixels(est, self.width, self.height)
        sen = self.sensor() if self.sensor is not None else None
        if sen is not None and sen.shape != est.shape:
            raise DatasetError(f"map frame {self.name}: sensor depth {sen.shape} and estimated depth {est.shape} "
                               "differ in size")
        return fuse_depth(est, sen)


def fused_frames(sensor_frames: Sequence, estimated_frames: Sequence) -> list:
    """`sensor_frames` (the dataset's, with sensor depth) whose `load_depth()` fuses in the depth of the
    frame of the same name in `estimated_frames`. Frames without sensor depth keep the estimate alone."""
    by_name = {f.name: f for f in estimated_frames}
    out = []
    for f in sensor_frames:
        est = by_name.get(f.name)
        if est is None:
            raise DatasetError(f"map frame {f.name} has no estimated depth to fuse")
        loader = est.depth_loader if isinstance(est.depth_loader, GridDepth) else est.load_depth
        out.append(replace(f, depth_loader=FusedDepth(f.name, loader, f.depth_loader, f.camera.width,
                                                      f.camera.height)))
    return out
