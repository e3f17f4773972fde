"""Public entry points: input validation, conversion to focal-normalised correspondences, dispatch to
the LO-RANSAC loop (numpy / OpenCL kernels) or to the PoseLib reference."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from imloc.core.errors import InputError
from imloc.core.geometry import Camera, mean_focal, unproject_pixels
from imloc.runtime.pose.backends import BACKENDS, get_kernels
from imloc.runtime.pose.blas_threads import single_threaded_blas
from imloc.runtime.pose.data import Correspondences
from imloc.runtime.pose.estimators import AbsolutePoseEstimator, GeneralizedAbsolutePoseEstimator
from imloc.runtime.pose.options import PoseResult, RansacOptions
from imloc.runtime.pose.ransac import refine_from_pose, run_ransac
from imloc.runtime.status import Status

MIN_CORRESPONDENCES = 4


def estimate_absolute_pose(
    points2d: np.ndarray,
    points3d: np.ndarray,
    camera: Camera | np.ndarray,
    weights: np.ndarray | None = None,
    options: RansacOptions | dict | None = None,
    backend: str = "numpy",
    initial_pose: tuple[np.ndarray, np.ndarray] | None = None,
) -> PoseResult:
    """Robust world-to-camera pose from 2D-3D matches.

    points2d [N, 2] pixels, points3d [N, 3] world, camera: `Camera` (a distorted one's points are undistorted, the
    solvers being pinhole) or a 3x3 K,
    weights [N] match confidences in [0, 1] or None (all 1). backend: numpy | opencl | poselib
    (PoseLib has no per-match weights: they are ignored there). initial_pose (R [3, 3], t [3]): a predicted
    world-to-camera pose scored as the loop's first model (numpy / opencl; PoseLib ignores it).
    """
    return _estimate(
        [points2d], [points3d], [camera], [(np.eye(3), np.zeros(3))],
        None if weights is None else [weights], options, backend, generalized=False, initial=initial_pose,
    )


def refine_absolute_pose(
    points2d: np.ndarray,
    points3d: np.ndarray,
    camera: Camera | np.ndarray,
    initial_pose: tuple[np.ndarray, np.ndarray],
    weights: np.ndarray | None = None,
    options: RansacOptions | dict | None = None,
    backend: str = "numpy",
) -> PoseResult:
    """World-to-camera pose by local optimisation only, from `initial_pose` (R [3, 3], t [3]) predicted close
    to the truth (a tracker's): no minimal samples, the LO-RANSAC loop's truncated-loss LM with a shrinking
    threshold, then its final Cauchy refinement. Shapes as `estimate_absolute_pose`; inputs are validated
    the same way. PoseLib has no such mode: backend poselib runs the numpy kernels."""
    return _estimate(
        [points2d], [points3d], [camera], [(np.eye(3), np.zeros(3))],
        None if weights is None else [weights], options, backend, generalized=False, initial=initial_pose,
        sampling=False,
    )


def estimate_generalized_absolute_pose(
    points2d_list: Sequence[np.ndarray],
    points3d_list: Sequence[np.ndarray],
    cameras: Sequence[Camera | np.ndarray],
    rig_poses: Sequence[tuple[np.ndarray, np.ndarray]],
    weights: Sequence[np.ndarray | None] | None = None,
    options: RansacOptions | dict | None = None,
    backend: str = "numpy",
    initial_pose: tuple[np.ndarray, np.ndarray] | None = None,
) -> PoseResult:
    """Robust world-to-rig pose of a calibrated camera rig.

    Camera k sees points2d_list[k] [N_k, 2] (pixels) of points3d_list[k] [N_k, 3]; rig_poses[k] = (R_k, t_k)
    maps rig to camera k (x_k = R_k x_rig + t_k). Returns the rig pose (R, t): x_rig = R X + t; inliers are
    over the concatenation of all cameras' points, in order. Confidence weights, per-camera pixel thresholds
    (max_reproj_error over each camera's focal length), the local optimisation and the final refinement are the
    single-camera loop's. initial_pose: a predicted world-to-rig (R, t) seeding the loop, as in
    `estimate_absolute_pose`.
    """
    return _estimate(points2d_list, points3d_list, cameras, rig_poses, weights, options, backend, generalized=True,
                     initial=initial_pose)


def _estimate(points2d_list, points3d_list, cameras, rig_poses, weights, options, backend: str,
              generalized: bool, initial=None, sampling: bool = True) -> PoseResult:
    """Validation, conversion to focal-normalised correspondences and dispatch; P3P unless `generalized`.
    `initial` (R, t) seeds the loop; without `sampling` only the local optimisation from it runs."""
    t_start = time.perf_counter()
    opt = _options(options)
    if backend not in BACKENDS:
        raise InputError(f"unknown pose backend {backend!r}; known: {', '.join(BACKENDS)}")
    n_cams = len(cameras)
    if not (len(points2d_list) == len(points3d_list) == n_cams == len(rig_poses)) or n_cams == 0:
        raise InputError(
            f"need one points2d, points3d, camera and rig pose per camera, got {len(points2d_list)}, "
            f"{len(points3d_list)}, {n_cams}, {len(rig_poses)}"
        )
    if weights is not None and len(weights) != n_cams:
        raise InputError(f"need one weight array per camera, got {len(weights)} for {n_cams} cameras")
    xs, Xs, ws, thr2s, cam_R, cam_t, Ks, p2s = [], [], [], [], [], [], [], []
    for k in range(n_cams):
        camera, p2 = _pinhole(cameras[k], _points(points2d_list[k], 2, "points2d"))
        K, p3 = _intrinsics(camera), _points(points3d_list[k], 3, "points3d")
        p2s.append(p2)
        if len(p2) != len(p3):
            raise InputError(f"points2d has {len(p2)} rows but points3d has {len(p3)} (camera {k})")
        w = _weights(None if weights is None else weights[k], len(p2))
        Rk, tk = _rig_pose(rig_poses[k], k)
        f = mean_focal(K)
        xs.append(unproject_pixels(p2, K)[:, :2])  # focal-normalised
        Xs.append(p3)
        ws.append(w)
        thr2s.append(np.full(len(p2), (opt.max_reproj_error / f) ** 2))
        cam_R.append(Rk)
        cam_t.append(tk)
        Ks.append(K)
    # Work relative to the centroid: map coordinates far from the origin (projected CRS, 1e6 m) would
    # otherwise cost digits in R X + t (RESULTS "Figures from comments").
    X_all = np.concatenate(Xs)
    origin = X_all.mean(axis=0) if len(X_all) else np.zeros(3)
    Xs = [X - origin for X in Xs]
    counts = [len(x) for x in xs]
    bounds = np.concatenate([[0], np.cumsum(counts)]).astype(int)
    data = Correspondences(
        np.concatenate(xs), np.concatenate(Xs), np.concatenate(ws), np.concatenate(thr2s),
        np.stack(cam_R), np.stack(cam_t), [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])],
    )
    n = len(data)
    status = _precheck(data)
    if status is not None:
        return PoseResult(None, None, np.zeros(n, dtype=bool), float("inf"), 0, status, backend=backend,
                          time_s=time.perf_counter() - t_start)
    if initial is not None:
        R0, t0 = _rig_pose(initial, 0, "initial pose")
        initial = (R0, t0 + R0 @ origin)  # into the centred frame: R (X' + o) + t
    if not sampling:
        kernels = get_kernels("numpy" if backend == "poselib" else backend)
        with single_threaded_blas():
            res = refine_from_pose(AbsolutePoseEstimator(data, kernels), initial, opt, kernels)
    elif backend == "poselib":
        from imloc.runtime.pose.poselib_backend import estimate_with_poselib

        res = estimate_with_poselib(p2s, Xs, Ks, [(cam_R[k], cam_t[k]) for k in range(n_cams)], opt, generalized)
    else:
        kernels = get_kernels(backend)
        estimator = GeneralizedAbsolutePoseEstimator(data) if generalized else AbsolutePoseEstimator(data, kernels)
        with single_threaded_blas():
            res = run_ransac(estimator, opt, kernels, initial)
    if res.t is not None:
        res.t = res.t - res.R @ origin  # back to the caller's world frame
    res.time_s = time.perf_counter() - t_start
    res.timings["total"] = res.time_s
    return res


def _pinhole(camera, points2d: np.ndarray):
    """(pinhole camera, its points): a distorted Camera's points are undistorted once (the solvers are pinhole)."""
    if isinstance(camera, Camera) and camera.has_distortion:
        return camera.without_distortion(), camera.undistort_points(points2d)
    return camera, points2d


def _options(options) -> RansacOptions:
    if options is None:
        return RansacOptions()
    if isinstance(options, RansacOptions):
        return options
    if isinstance(options, dict):
        return RansacOptions.from_dict(options)
    raise InputError(f"options must be RansacOptions or a dict, got {type(options).__name__}")


def _intrinsics(camera) -> np.ndarray:
    if isinstance(camera, Camera):
        return camera.K
    K = np.asarray(camera, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"camera must be a Camera or a 3x3 K matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InputError("camera matrix K has NaN or inf entries")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"focal length must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if abs(K[0, 1]) > 1e-9 * K[0, 0] or np.any(K[2] != (0.0, 0.0, 1.0)) or K[1, 0] != 0:
        raise InputError("K must be a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
    return K


def _points(p, dim: int, name: str) -> np.ndarray:
    try:
        a = np.asarray(p, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name} is not a numeric array: {e}") from None
    if a.ndim != 2 or a.shape[1] != dim:
        raise InputError(f"{name} must have shape [N, {dim}], got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.isfinite(a).all(axis=1)))
        raise InputError(f"{name} has {bad} row(s) with NaN or inf")
    return a


def _weights(w, n: int) -> np.ndarray:
    if w is None:
        return np.ones(n)
    w = np.asarray(w, dtype=np.float64)
    if w.shape != (n,):
        raise InputError(f"weights must have shape [{n}], got {list(w.shape)}")
    if not np.all(np.isfinite(w)) or np.any(w < 0) or np.any(w > 1):
        raise InputError("weights must be finite match confidences in [0, 1]")
    return w


def _rig_pose(pose, k: int, what: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    what = what or f"rig pose {k}"
    try:
        R, t = (np.asarray(v, dtype=np.float64) for v in pose)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a pair (R [3, 3], t [3])") from None
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise InputError(f"{what} must be a finite pair (R [3, 3], t [3])")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise InputError(f"{what}: R is not a rotation matrix")
    return R, t


def _precheck(data: Correspondences) -> Status | None:
    """A status for inputs no pose can come from (too few usable points, identical or collinear points)."""
    usable = data.w > 0
    if np.count_nonzero(usable) < MIN_CORRESPONDENCES:
        return Status.TOO_FEW_CORRESPONDENCES
    X = data.X[usable]
    extent = np.abs(X).max() + 1.0
    Xc = X - X.mean(axis=0)
    s = np.sqrt(np.maximum(np.linalg.eigvalsh(Xc.T @ Xc)[::-1], 0.0))  # singular values of Xc
    if s[0] < 1e-9 * extent or s[1] < 1e-9 * s[0] * len(X) ** 0.5:
        return Status.DEGENERATE  # all 3D points identical or on one line
    if np.ptp(data.x[usable], axis=0).max() < 1e-12:
        return Status.DEGENERATE  # all image points identical
    return None
