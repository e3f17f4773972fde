"""Shared synthetic data for the pose tests: a three-camera rig with known rig-to-camera poses."""

import numpy as np
from imloc.core.geometry import Camera
from imloc.tools.pose_problems import CAMERA, make_scene, random_rotation


def rig_problem(seed, n_per_cam=600, outlier_ratio=0.5):
    """(points2d list, points3d list, cameras, rig poses, true R, true t, true inlier mask over all points)."""
    rng = np.random.default_rng(seed)
    R, t = random_rotation(rng), rng.uniform(-1, 1, 3)
    cams = [CAMERA, Camera("SIMPLE_PINHOLE", 800, 600, (700.0, 399.5, 299.5)), CAMERA]
    rig = [(np.eye(3), np.zeros(3))] + [(random_rotation(rng), rng.uniform(-0.5, 0.5, 3)) for _ in range(2)]
    p2, p3, truth = [], [], []
    for k, (cam, (Rk, tk)) in enumerate(zip(cams, rig)):
        # The scene seen by camera k: its world-to-camera pose is (Rk R, Rk t + tk).
        s = make_scene(n_per_cam, outlier_ratio, seed=seed * 10 + k, camera=cam, R=Rk @ R, t=Rk @ t + tk)
        p2.append(s.points2d)
        p3.append(s.points3d)
        truth.append(s.is_inlier)
    return p2, p3, cams, rig, R, t, np.concatenate(truth)
