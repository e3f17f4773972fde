"""Correspondences in the form the solvers and scorers use: focal-normalised image points, world points,
confidences, and for camera rigs the camera each point was seen by."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Correspondences:
    """N 2D-3D correspondences, sorted by camera. Shapes: x [N, 2] focal-normalised, X [N, 3] world,
    w [N] confidence, thr2 [N] squared inlier threshold in normalised units (per point: cameras differ
    in focal length), cam_R [C, 3, 3], cam_t [C, 3] rig-to-camera poses, cam_slices: C slices into the rows."""

    x: np.ndarray
    X: np.ndarray
    w: np.ndarray
    thr2: np.ndarray
    cam_R: np.ndarray
    cam_t: np.ndarray
    cam_slices: list[slice]
    # what a backend derives from these rows once and reuses across batches (design matrices, device buffers)
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.x)

    @property
    def single_camera(self) -> bool:
        """One camera at the rig origin: camera pose and rig pose coincide (the plain absolute case)."""
        return len(self.cam_slices) == 1 and np.array_equal(self.cam_R[0], np.eye(3)) and not self.cam_t[0].any()

    @property
    def cam_index(self) -> np.ndarray:
        idx = np.empty(len(self), dtype=np.int32)
        for k, s in enumerate(self.cam_slices):
            idx[s] = k
        return idx

    def subset(self, idx: np.ndarray) -> Correspondences:
        """Rows `idx` (sorted here, so camera groups stay contiguous)."""
        idx = np.sort(np.asarray(idx))
        cam = self.cam_index[idx]
        bounds = np.searchsorted(cam, np.arange(len(self.cam_slices) + 1))
        slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
        return Correspondences(self.x[idx], self.X[idx], self.w[idx], self.thr2[idx], self.cam_R, self.cam_t, slices)

    def camera_poses(self, R: np.ndarray, t: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """World-to-camera poses of camera k for rig poses R [M, 3, 3], t [M, 3]."""
        return self.cam_R[k] @ R, t @ self.cam_R[k].T + self.cam_t[k]
