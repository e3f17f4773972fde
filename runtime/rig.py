"""Camera rigs: several calibrated cameras exposed at one instant -> one world-to-rig pose.

Each camera retrieves its own top-K map images (the rig's `retrieved` list is the merge of the cameras' lists, best
score per map image), matches and lifts them as `Localizer.localize` does; then ONE generalized LO-RANSAC runs over
every camera's 2D-3D correspondences (`imloc.runtime.pose.estimate_generalized_absolute_pose`: gP3P samples,
confidence-weighted MSAC with per-camera pixel thresholds, the same local optimisation and final refinement as the
single-camera loop). A camera that sees nothing useful (a blank wall) only adds outliers or nothing: the pose comes
from the others. When a single camera has correspondences, its P3P pose is the rig's through the calibration
(gP3P with one camera spans the same poses at twice the hypotheses).

Rig calibration: `rig_from_cameras[k]` maps camera k's coordinates into the rig frame (x_rig = R x_cam + t), as a 4x4
matrix or an (R [3, 3], t [3]) pair; the pose solver wants its inverse, camera_from_rig.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from imloc.core.errors import InputError
from imloc.core.geometry import Camera
from imloc.runtime.status import Status, Verdict

if TYPE_CHECKING:
    from imloc.runtime.localizer import Localizer, Prior

RIGID_TOLERANCE = 1e-6  # |R R^T - I| and |det R - 1|: calibration files carry ~1e-9 of rounding
MAX_CAMERAS = 16
# A gP3P sample costs ~10x a P3P one (measured 0.17 vs 0.018 s per 1000 in numpy: an 8x8 eigenproblem each), so
# the rig loop draws at most this share of the single-camera max_iterations: a hopeless rig query then costs
# about twice a hopeless single-camera one (28 s instead of 5.6 s at 100 000 samples), and the adaptive stop still
# reaches all-inlier samples down to an ~11 % inlier ratio at success_prob 0.9999.
GP3P_ITERATION_SHARE = 0.2


def rigid_pair(T, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(R [3, 3], t [3]) of a 4x4 rigid matrix or an (R, t) pair; InputError naming `what` otherwise."""
    try:
        if isinstance(T, (tuple, list)) and len(T) == 2:
            R, t = (np.asarray(v, dtype=np.float64) for v in T)
        else:
            M = np.asarray(T, dtype=np.float64)
            if M.shape != (4, 4):
                raise InputError(f"{what} must be a 4x4 matrix or an (R [3, 3], t [3]) pair, got shape {M.shape}")
            if np.abs(M[3] - (0, 0, 0, 1)).max() > RIGID_TOLERANCE:
                raise InputError(f"{what} is not a rigid transform (last row {M[3].tolist()}, expected [0, 0, 0, 1])")
            R, t = M[:3, :3], M[:3, 3]
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a 4x4 matrix or an (R [3, 3], t [3]) pair of numbers") from None
    if R.shape != (3, 3) or t.shape != (3,):
        raise InputError(f"{what} must be a 4x4 matrix or an (R [3, 3], t [3]) pair, got shapes {R.shape}, {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise InputError(f"{what} has NaN or inf entries")
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > RIGID_TOLERANCE or abs(np.linalg.det(R) - 1.0) > RIGID_TOLERANCE:
        raise InputError(f"{what} is not a rigid transform (rotation part off orthonormal by {err:.2g}, "
                         f"det {np.linalg.det(R):.4g}; a scale or shear is not a rig calibration)")
    return R, t


def invert(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return R.T, -R.T @ t


def check_rig(images: Sequence, cameras: Sequence, rig_from_cameras: Sequence) -> list[tuple[np.ndarray, np.ndarray]]:
    """Validate a rig query; returns camera_from_rig (R, t) per camera."""
    for name, seq in (("images", images), ("cameras", cameras), ("rig_from_cameras", rig_from_cameras)):
        if isinstance(seq, (np.ndarray, str, os.PathLike)) or not isinstance(seq, Sequence):
            raise InputError(f"localize_rig: {name} must be a list (one entry per camera), got {type(seq).__name__}")
    if not (len(images) == len(cameras) == len(rig_from_cameras)):
        raise InputError(f"localize_rig: got {len(images)} images, {len(cameras)} cameras and "
                         f"{len(rig_from_cameras)} rig_from_cameras; need one of each per camera")
    if not 1 <= len(images) <= MAX_CAMERAS:
        raise InputError(f"localize_rig: a rig has 1 to {MAX_CAMERAS} cameras, got {len(images)}")
    for k, cam in enumerate(cameras):
        if not isinstance(cam, Camera):
            raise InputError(f"localize_rig: cameras[{k}] must be an imloc.core.geometry.Camera, "
                             f"got {type(cam).__name__}")
    return [invert(*rigid_pair(T, f"rig_from_cameras[{k}]")) for k, T in enumerate(rig_from_cameras)]


class _CameraSet(NamedTuple):
    """One camera's lifted correspondences: p2d [N, 2] in the prepared image, p3d [N, 3], w [N], owner [N] (index
    into `indices`, the map images it matched), and the pinhole points/camera the solver gets."""

    k: int
    camera: Camera
    p2d: np.ndarray
    p3d: np.ndarray
    w: np.ndarray
    owner: np.ndarray
    indices: list[int]
    p2d_solver: np.ndarray
    camera_solver: Camera


@dataclass
class CameraEvidence:
    """What one camera of a rig contributed (the world-to-camera pose is the rig pose through the calibration)."""

    index: int
    retrieved: list[tuple[str, float]] = field(default_factory=list)
    num_correspondences: int = 0
    num_inliers: int = 0
    inlier_spread: float = 0.0
    correspondences_per_image: dict[str, int] = field(default_factory=dict)
    inliers_per_image: dict[str, int] = field(default_factory=dict)
    R: np.ndarray | None = None
    t: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {
            "index": self.index, "retrieved": [[n, float(s)] for n, s in self.retrieved],
            "num_correspondences": self.num_correspondences, "num_inliers": self.num_inliers,
            "inlier_spread": float(self.inlier_spread), "correspondences_per_image": self.correspondences_per_image,
            "inliers_per_image": self.inliers_per_image,
            "R": None if self.R is None else self.R.tolist(), "t": None if self.t is None else self.t.tolist(),
        }


@dataclass
class RigResult(Verdict):
    """Outcome of a rig query. `R`, `t`: world-to-rig (x_rig = R X + t); only `status == "ok"` is a localization."""

    status: Status
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    num_inliers: int = 0
    inlier_ratio: float = 0.0
    num_correspondences: int = 0
    retrieved: list[tuple[str, float]] = field(default_factory=list)  # merged over cameras, best first
    cameras: list[CameraEvidence] = field(default_factory=list)
    times: dict[str, float] = field(default_factory=dict)  # seconds per stage summed over cameras, keys STAGES
    message: str = ""
    ransac_iterations: int = 0
    solver: str = ""  # gp3p (several cameras with correspondences) | p3p (one)

    def to_dict(self) -> dict:
        return {
            "status": str(self.status), "message": self.message,
            "R": None if self.R is None else np.asarray(self.R).tolist(),
            "t": None if self.t is None else np.asarray(self.t).tolist(),
            "center": None if self.R is None else self.center.tolist(),
            "num_inliers": int(self.num_inliers), "inlier_ratio": float(self.inlier_ratio),
            "num_correspondences": int(self.num_correspondences), "ransac_iterations": int(self.ransac_iterations),
            "solver": self.solver, "retrieved": [[n, float(s)] for n, s in self.retrieved],
            "cameras": [c.to_dict() for c in self.cameras], "times": {k: float(v) for k, v in self.times.items()},
        }


def match_images(loc: Localizer, image: np.ndarray, indices: list[int]) -> tuple[list, dict, dict[str, float]]:
    """`Localizer._match` of a prepared image against map images `indices` with their depths:
    (matches, depths by index, {"decode": s, "matching": s})."""
    t0 = time.perf_counter()
    depths = {i: loc.maps.depth(i) for i in indices}
    t1 = time.perf_counter()
    matches, decode_s = loc._match(image, indices)
    return matches, depths, {"decode": t1 - t0 + decode_s, "matching": time.perf_counter() - t1 - decode_s}


def localize_rig(loc: Localizer, images: Sequence, cameras: Sequence[Camera], rig_from_cameras: Sequence,
                 prior: Prior | None = None) -> RigResult:
    """World-to-rig pose of images [C] (H x W x 3 arrays or paths) seen by cameras [C] with calibration
    rig_from_cameras [C] (4x4 or (R, t)). The prior, if any, restricts every camera's retrieval."""
    from imloc.runtime.localizer import STAGES, inlier_spread

    cam_from_rig = check_rig(images, cameras, rig_from_cameras)
    times = dict.fromkeys(STAGES, 0.0)
    t_start = time.perf_counter()
    evidence = [CameraEvidence(k) for k in range(len(images))]
    per_cam: list[_CameraSet] = []
    merged: dict[int, float] = {}
    for k, (image, camera) in enumerate(zip(images, cameras)):
        try:
            image, camera = loc.prepare(image, camera)
        except InputError as e:
            raise InputError(f"rig camera {k}: {e}") from None
        t0 = time.perf_counter()
        retrieved = loc._retrieve(image, prior)
        times["retrieval"] += time.perf_counter() - t0
        evidence[k].retrieved = [(loc.names[i], s) for i, s in retrieved]
        for i, s in retrieved:
            merged[i] = max(s, merged.get(i, -np.inf))
        if not retrieved:
            continue
        indices = [i for i, _ in retrieved]
        matches, depths, stage = match_images(loc, image, indices)
        for key, v in stage.items():
            times[key] += v
        t0 = time.perf_counter()
        p2d, p3d, w, owner = loc._lift(indices, matches, depths)
        times["lifting"] += time.perf_counter() - t0
        evidence[k].num_correspondences = len(p2d)
        evidence[k].correspondences_per_image = {loc.names[i]: int((owner == j).sum()) for j, i in enumerate(indices)}
        if camera.has_distortion:  # the solvers are pinhole: undistort the query points once
            p2d_solver, camera_solver = camera.undistort_points(p2d), camera.without_distortion()
        else:
            p2d_solver, camera_solver = p2d, camera
        per_cam.append(_CameraSet(k, camera, p2d, p3d, w, owner, indices, p2d_solver, camera_solver))

    retrieved_all = sorted(((loc.names[i], s) for i, s in merged.items()), key=lambda x: -x[1])
    n_total = sum(len(c.p2d) for c in per_cam)
    base = {"retrieved": retrieved_all, "cameras": evidence, "num_correspondences": n_total}
    if not merged:
        times["total"] = time.perf_counter() - t_start
        return RigResult(Status.NO_RETRIEVAL_MATCH, times=times, **base,
                         message="no map image within the prior" if prior else "no map image retrieved")
    if n_total < max(4, loc.conf["min_correspondences"]):
        times["total"] = time.perf_counter() - t_start
        return RigResult(Status.TOO_FEW_MATCHES, times=times, message=f"{n_total} lifted correspondences", **base)

    active = [c for c in per_cam if len(c.p2d)]
    t0 = time.perf_counter()
    if len(active) == 1:  # P3P on the one camera, composed with its calibration
        c = active[0]
        pose = loc._estimate(c.p2d_solver, c.p3d, c.w, c.camera_solver)
        if pose.R is not None:
            Rk, tk = cam_from_rig[c.k]
            pose.R, pose.t = Rk.T @ pose.R, Rk.T @ (pose.t - tk)
        solver = "p3p"
    else:
        from dataclasses import replace

        from imloc.runtime.pose import estimate_generalized_absolute_pose

        opt = loc.ransac_options
        opt = replace(opt, max_iterations=max(opt.min_iterations, int(opt.max_iterations * GP3P_ITERATION_SHARE)))
        pose = estimate_generalized_absolute_pose(
            [c.p2d_solver for c in active], [c.p3d for c in active], [c.camera_solver for c in active],
            [cam_from_rig[c.k] for c in active], [c.w for c in active], opt, backend=loc.conf["ransac"]["backend"])
        solver = "gp3p"
    times["ransac"] = time.perf_counter() - t0
    inliers = np.asarray(pose.inliers, dtype=bool) if pose.inliers is not None else np.zeros(n_total, bool)
    offset, spreads = 0, []
    for c in active:  # the solver's inliers are over the active cameras' points, in order
        inl = inliers[offset: offset + len(c.p2d)]
        offset += len(c.p2d)
        ev = evidence[c.k]
        ev.num_inliers = int(inl.sum())
        ev.inliers_per_image = {loc.names[i]: int(inl[c.owner == j].sum()) for j, i in enumerate(c.indices)}
        ev.inlier_spread = inlier_spread(c.p2d[inl], c.camera.width, c.camera.height)
        spreads.append(ev.inlier_spread)
    if pose.R is not None:
        for k, ev in enumerate(evidence):
            Rk, tk = cam_from_rig[k]
            ev.R, ev.t = Rk @ pose.R, Rk @ pose.t + tk
    n_in = int(inliers.sum())
    ratio = n_in / n_total
    # one camera with well spread inliers fixes the rig; inliers huddled in every camera do not
    status, message = loc.verdict(pose.status, n_in, n_total,
                                  lambda: (max(spreads, default=0.0), "the best-spread camera's image"))
    times["total"] = time.perf_counter() - t_start
    return RigResult(status, R=pose.R, t=pose.t, num_inliers=n_in, inlier_ratio=ratio, times=times, message=message,
                     ransac_iterations=int(getattr(pose, "num_iterations", 0) or 0), solver=solver, **base)
