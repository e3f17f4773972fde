"""PoseLib as a reference estimator behind the public interface (`backend="poselib"`).

PoseLib has no per-match weights, so confidences are ignored on this path. Its options are mapped
from `RansacOptions` (threshold, iteration limits, success probability, seed); the final refinement is
PoseLib's own (Cauchy loss)."""

from __future__ import annotations

import time

import numpy as np
from imloc.core.errors import InputError
from imloc.runtime.pose.options import PoseResult, RansacOptions
from imloc.runtime.status import Status


def _camera_dict(K: np.ndarray) -> dict:
    w, h = int(round(2 * (K[0, 2] + 0.5))), int(round(2 * (K[1, 2] + 0.5)))
    return {"model": "PINHOLE", "width": max(w, 1), "height": max(h, 1),
            "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}


def _pose(poselib, R, t):
    pose = poselib.CameraPose()
    pose.R = np.asarray(R, dtype=np.float64)
    pose.t = np.asarray(t, dtype=np.float64)
    return pose


def ransac_dict(opt: RansacOptions) -> dict:
    return {
        "max_reproj_error": opt.max_reproj_error, "max_iterations": opt.max_iterations,
        "min_iterations": opt.min_iterations, "success_prob": opt.success_prob,
        "dyn_num_trials_mult": opt.dyn_num_trials_mult, "seed": int(opt.seed) & 0xFFFFFFFF,
    }


def estimate_with_poselib(points2d_list, points3d_list, Ks, rig_poses, opt: RansacOptions,
                          generalized: bool) -> PoseResult:
    try:
        import poselib
    except ImportError:
        raise InputError("backend 'poselib' needs the poselib package (pip install poselib)") from None
    t0 = time.perf_counter()
    p2 = [np.ascontiguousarray(p, dtype=np.float64) for p in points2d_list]
    p3 = [np.ascontiguousarray(p, dtype=np.float64) for p in points3d_list]
    # Final refinement as ours: Cauchy loss, scale final_loss_scale * threshold (pixels; PoseLib divides by f).
    bundle = {"max_iterations": opt.final_iterations if opt.final_refinement else 0, "loss_type": "CAUCHY",
              "loss_scale": opt.final_loss_scale * opt.max_reproj_error}
    if generalized:
        ext = [_pose(poselib, R, t) for R, t in rig_poses]
        pose, info = poselib.estimate_generalized_absolute_pose(
            p2, p3, ext, [_camera_dict(K) for K in Ks], ransac_dict(opt), bundle
        )
        inliers = np.concatenate([np.asarray(m, dtype=bool) for m in info["inliers"]])
    else:
        pose, info = poselib.estimate_absolute_pose(p2[0], p3[0], _camera_dict(Ks[0]), ransac_dict(opt), bundle)
        inliers = np.asarray(info["inliers"], dtype=bool)
    elapsed = time.perf_counter() - t0
    ok = int(inliers.sum()) >= max(opt.min_inliers, 4)
    return PoseResult(
        pose.R.copy() if ok else None, pose.t.copy() if ok else None, inliers, float(info.get("model_score", np.nan)),
        int(info.get("iterations", info.get("num_iterations", 0))), Status.OK if ok else Status.NO_CONSENSUS,
        backend="poselib", time_s=elapsed, timings={"total": elapsed},
    )
