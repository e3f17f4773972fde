"""Absolute pose: minimal solvers (P3P, gP3P) apart from the robust LO-RANSAC loop and its backends.

    from imloc.runtime.pose import estimate_absolute_pose, RansacOptions
    res = estimate_absolute_pose(points2d, points3d, camera, weights=None, options=RansacOptions(), backend="numpy")
"""

from imloc.runtime.pose.api import estimate_absolute_pose, estimate_generalized_absolute_pose, refine_absolute_pose
from imloc.runtime.pose.options import PoseResult, RansacOptions

__all__ = ["estimate_absolute_pose", "estimate_generalized_absolute_pose", "refine_absolute_pose", "RansacOptions",
           "PoseResult"]
