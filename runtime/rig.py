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
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
from imloc.core.errors import InputError
from imloc.core.geometry import Camera
from imloc.runtime.result import Outcome, Prior, StageTimer, inlier_spread
from imloc.runtime.stages import Lifted, Stages
from imloc.runtime.status import Status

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
    """One camera's lifted correspondences (points in its prepared image) and that image's camera."""

    k: int
    camera: Camera
    lifted: Lifted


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
class RigResult(Outcome):
    """Outcome of a rig query. `R`, `t`: world-to-rig (x_rig = R X + t); `retrieved` merges the cameras' lists (best
    score per map image); `times` sums the cameras' stages; only `status == "ok"` is a localization."""

    cameras: list[CameraEvidence] = field(default_factory=list)
    solver: str = ""  # gp3p (several cameras with correspondences) | p3p (one)

    def to_dict(self) -> dict:
        return super().to_dict() | {"solver": self.solver, "cameras": [c.to_dict() for c in self.cameras]}


def localize_rig(loc: Stages, images: Sequence, cameras: Sequence[Camera], rig_from_cameras: Sequence,
                 prior: Prior | None = None) -> RigResult:
    """World-to-rig pose of images [C] (H x W x 3 arrays or paths) seen by cameras [C] with calibration
    rig_from_cameras [C] (4x4 or (R, t)), over the Localizer's stages. The prior, if any, restricts every camera's
    retrieval."""
    cam_from_rig = check_rig(images, cameras, rig_from_cameras)
    timer = StageTimer()
    evidence = [CameraEvidence(k) for k in range(len(images))]
    per_cam, merged = _camera_sets(loc, images, cameras, prior, timer, evidence)
    retrieved_all = sorted(((loc.names[i], s) for i, s in merged.items()), key=lambda x: -x[1])
    n_total = sum(len(c.lifted) for c in per_cam)
    base = {"retrieved": retrieved_all, "cameras": evidence, "num_correspondences": n_total}
    if not merged:
        return RigResult(Status.NO_RETRIEVAL_MATCH, times=timer.done(), **base,
                         message="no map image within the prior" if prior else "no map image retrieved")
    if loc.too_few(n_total):
        return RigResult(Status.TOO_FEW_MATCHES, times=timer.done(), message=f"{n_total} lifted correspondences",
                         **base)
    active = [c for c in per_cam if len(c.lifted)]
    with timer.stage("ransac"):
        pose, solver = _rig_pose(loc, active, cam_from_rig)
    inliers = np.asarray(pose.inliers, dtype=bool) if pose.inliers is not None else np.zeros(n_total, bool)
    spreads = _camera_inliers(loc, active, inliers, evidence)
    if pose.R is not None:
        for k, ev in enumerate(evidence):
            Rk, tk = cam_from_rig[k]
            ev.R, ev.t = Rk @ pose.R, Rk @ pose.t + tk
    n_in = int(inliers.sum())
    # one camera with well spread inliers fixes the rig; inliers huddled in every camera do not
    status, message = loc.verdict(pose.status, n_in, n_total,
                                  lambda: (max(spreads, default=0.0), "the best-spread camera's image"))
    return RigResult(status, R=pose.R, t=pose.t, num_inliers=n_in, inlier_ratio=n_in / n_total, times=timer.done(),
                     message=message, ransac_iterations=int(getattr(pose, "num_iterations", 0) or 0), solver=solver,
                     **base)


def _camera_sets(loc: Stages, images: Sequence, cameras: Sequence[Camera], prior: Prior | None,
                 timer: StageTimer, evidence: list[CameraEvidence]) -> tuple[list[_CameraSet], dict[int, float]]:
    """Each camera prepared, retrieved, matched and lifted: ([_CameraSet] of the cameras that retrieved something,
    {map image: best score over the cameras})."""
    per_cam, merged = [], {}
    for k, (image, camera) in enumerate(zip(images, cameras)):
        try:
            image, camera = loc.prepare(image, camera)
        except InputError as e:
            raise InputError(f"rig camera {k}: {e}") from None
        with timer.stage("retrieval"):
            retrieved = loc.retrieve(image, prior)
        evidence[k].retrieved = [(loc.names[i], s) for i, s in retrieved]
        for i, s in retrieved:
            merged[i] = max(s, merged.get(i, -np.inf))
        if not retrieved:
            continue
        found = loc.match(image, [i for i, _ in retrieved], timer)
        with timer.stage("lifting"):
            lifted = loc.lift(found)
        evidence[k].num_correspondences = len(lifted)
        evidence[k].correspondences_per_image = lifted.per_image(loc.names)
        per_cam.append(_CameraSet(k, camera, lifted))
    return per_cam, merged


def _rig_pose(loc: Stages, active: list[_CameraSet], cam_from_rig: list):
    """(world-to-rig pose, solver): P3P through the calibration when one camera has correspondences, else one
    generalized LO-RANSAC over all of them, its samples bounded by GP3P_ITERATION_SHARE."""
    if len(active) == 1:
        c = active[0]
        pose = loc.estimate(c.lifted, c.camera)
        if pose.R is not None:
            Rk, tk = cam_from_rig[c.k]
            pose.R, pose.t = Rk.T @ pose.R, Rk.T @ (pose.t - tk)
        return pose, "p3p"
    from imloc.runtime.pose import estimate_generalized_absolute_pose

    opt = loc.ransac_options
    opt = replace(opt, max_iterations=max(opt.min_iterations, int(opt.max_iterations * GP3P_ITERATION_SHARE)))
    pose = estimate_generalized_absolute_pose(
        [c.lifted.points2d for c in active], [c.lifted.points3d for c in active], [c.camera for c in active],
        [cam_from_rig[c.k] for c in active], [c.lifted.weights for c in active], opt,
        backend=loc.conf["ransac"]["backend"])
    return pose, "gp3p"


def _camera_inliers(loc: Stages, active: list[_CameraSet], inliers: np.ndarray,
                    evidence: list[CameraEvidence]) -> list[float]:
    """Each active camera's inliers into its evidence (the solver's inliers run over their points, in order);
    returns their inlier spreads."""
    offset, spreads = 0, []
    for c in active:
        inl = inliers[offset: offset + len(c.lifted)]
        offset += len(c.lifted)
        ev = evidence[c.k]
        ev.num_inliers = int(inl.sum())
        ev.inliers_per_image = c.lifted.per_image(loc.names, inl)
        ev.inlier_spread = inlier_spread(c.lifted.points2d[inl], c.camera.width, c.camera.height)
        spreads.append(ev.inlier_spread)
    return spreads
