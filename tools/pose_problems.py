"""Synthetic absolute-pose problems for tests and `imloc bench ransac`: a 640x480 camera (f = 525),
points 1-6 m in front, Gaussian pixel noise, outliers uniform in the image and in the depth range."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from imloc.core.geometry import Camera, qvec_to_rotmat

CAMERA = Camera("PINHOLE", 640, 480, (525.0, 525.0, 319.5, 239.5))


@dataclass
class Scene:
    points2d: np.ndarray  # [N, 2] pixels
    points3d: np.ndarray  # [N, 3] world
    weights: np.ndarray | None  # [N] confidences, None for unweighted scenes
    is_inlier: np.ndarray  # [N] bool
    R: np.ndarray  # true world-to-camera pose
    t: np.ndarray
    camera: Camera


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation: a normalised Gaussian quaternion."""
    return qvec_to_rotmat(rng.standard_normal(4))


def backproject(camera: Camera, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    return camera.unproject(uv) * np.asarray(depth)[:, None]


def make_scene(
    n: int,
    outlier_ratio: float,
    seed: int = 0,
    noise_px: float = 1.0,
    weighted: bool = False,
    camera: Camera = CAMERA,
    R: np.ndarray | None = None,
    t: np.ndarray | None = None,
) -> Scene:
    """n correspondences, a fraction `outlier_ratio` of them wrong. Weighted scenes give inliers
    confidences in U(0.3, 1) and outliers U(0, 0.5), overlapping as dense matchers' certainties do."""
    rng = np.random.default_rng(seed)
    R = random_rotation(rng) if R is None else R
    t = rng.uniform(-2, 2, 3) if t is None else t
    size = np.array([camera.width, camera.height], dtype=float)
    uv = rng.uniform(0, 1, (n, 2)) * size - 0.5
    Xc = backproject(camera, uv, rng.uniform(1.0, 6.0, n))
    X = (Xc - t) @ R  # R^T (Xc - t)
    obs = uv + rng.normal(0.0, noise_px, (n, 2))
    is_inlier = np.ones(n, dtype=bool)
    n_out = int(round(outlier_ratio * n))
    out = rng.choice(n, n_out, replace=False)
    is_inlier[out] = False
    obs[out] = rng.uniform(0, 1, (n_out, 2)) * size - 0.5
    weights = None
    if weighted:
        weights = rng.uniform(0.3, 1.0, n)
        weights[out] = rng.uniform(0.0, 0.5, n_out)
    return Scene(obs, X, weights, is_inlier, R, t, camera)
