"""Cameras and poses, COLMAP conventions: world-to-camera (R, t), quaternions w first,
pixel centres at integer coordinates (the centre of the top-left pixel is (0, 0))."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from imloc.core.errors import InputError

# Parameter names per supported COLMAP model; distortion-free models are what the maps store.
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}


@dataclass(frozen=True)
class Camera:
    """A calibrated camera: COLMAP model name, image size in pixels and model parameters."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise InputError(f"unknown camera model {self.model!r}; known: {', '.join(CAMERA_MODELS)}")
        if len(self.params) != len(CAMERA_MODELS[self.model]):
            raise InputError(
                f"camera model {self.model} takes {len(CAMERA_MODELS[self.model])} parameters, "
                f"got {len(self.params)}"
            )
        if not (isinstance(self.width, int) and isinstance(self.height, int)) or self.width < 1 or self.height < 1:
            raise InputError(f"camera size must be positive integers, got {self.width}x{self.height}")
        p = np.asarray(self.params, dtype=np.float64)
        if not np.all(np.isfinite(p)):
            raise InputError(f"camera parameters must be finite, got {self.params}")
        fx, fy, cx, cy = self._pinhole()
        if fx <= 0 or fy <= 0:
            raise InputError(f"focal length must be positive, got fx={fx}, fy={fy}")
        # A principal point far outside the image means the intrinsics belong to another size.
        if not (-0.5 * self.width <= cx <= 1.5 * self.width and -0.5 * self.height <= cy <= 1.5 * self.height):
            raise InputError(
                f"principal point ({cx}, {cy}) is inconsistent with image size {self.width}x{self.height}"
            )

    def _pinhole(self) -> tuple[float, float, float, float]:
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            return float(p[0]), float(p[0]), float(p[1]), float(p[2])
        return float(p[0]), float(p[1]), float(p[2]), float(p[3])

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix (distortion ignored)."""
        fx, fy, cx, cy = self._pinhole()
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def distortion(self) -> tuple[float, float, float, float]:
        """OpenCV's (k1, k2, p1, p2) of this model: SIMPLE_RADIAL (k, 0, 0, 0), RADIAL (k1, k2, 0, 0), OPENCV
        as given, zeros for the pinhole models."""
        p = [float(v) for v in self.params]
        if self.model == "SIMPLE_RADIAL":
            return (p[3], 0.0, 0.0, 0.0)
        if self.model == "RADIAL":
            return (p[3], p[4], 0.0, 0.0)
        if self.model == "OPENCV":
            return (p[4], p[5], p[6], p[7])
        return (0.0, 0.0, 0.0, 0.0)

    @property
    def dist_coeffs(self) -> np.ndarray:
        """`distortion` as the float64 vector OpenCV's functions take (the one place it is built)."""
        return np.array(self.distortion, dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        return any(v != 0 for v in self.distortion)

    def undistort_points(self, xy: np.ndarray) -> np.ndarray:
        """Pixels `xy [N, 2]` of this camera -> float64 pixels `[N, 2]` of `without_distortion()` (the pinhole
        with the same K: what `cv2.remap` of the image with this camera's tables gives, i.e. what maps store)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            return xy.copy()
        import cv2  # here, not at the top: the rest of core stays free of OpenCV

        # OpenCV's default 5 iterations stop short in the corners, while the image side (cv2.initUndistortRectifyMap)
        # is exact: iterate to convergence to match it (docs/RESULTS "Figures from comments")
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
        K = self.K
        return cv2.undistortPoints(xy.reshape(-1, 1, 2), K, self.dist_coeffs, None, None, K, criteria).reshape(-1, 2)

    def without_distortion(self) -> Camera:
        """The PINHOLE camera with the same size, focal lengths and principal point (what undistortion maps to)."""
        K = self.K
        return Camera("PINHOLE", self.width, self.height, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))

    def unproject(self, xy: np.ndarray) -> np.ndarray:
        """Pixels `xy [N, 2]` -> rays `[N, 3]` in the camera frame with z = 1 (pinhole part; distortion ignored)."""
        return unproject_pixels(xy, self.K)

    def project(self, X: np.ndarray) -> np.ndarray:
        """Points `X [N, 3]` in the camera frame -> pixels `[N, 2]` (pinhole part; distortion ignored)."""
        return project_points(X, self.K)

    def scaled(self, width: int, height: int, keep_distortion: bool = False) -> Camera:
        """The pinhole camera of this image resized to `width` x `height` (pixel-centre convention); with
        `keep_distortion`, a distorted camera stays distorted (OPENCV: the coefficients act on normalized
        coordinates, which resizing leaves as they are)."""
        sx, sy = width / self.width, height / self.height
        fx, fy, cx, cy = self._pinhole()
        K = (fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5)
        if keep_distortion and self.has_distortion:
            return Camera("OPENCV", int(width), int(height), K + self.distortion)
        return Camera("PINHOLE", int(width), int(height), K)

    def to_dict(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height, "params": list(self.params)}

    @staticmethod
    def from_dict(d: dict) -> Camera:
        return Camera(str(d["model"]), int(d["width"]), int(d["height"]), tuple(float(v) for v in d["params"]))


def unproject_pixels(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels `xy [N, 2]` -> rays `[N, 3]` (z = 1) of the pinhole `K` (3x3); `Camera.unproject` for a Camera.
    Scaled by z-depth (`rays * z[:, None]`) they are the camera-frame points."""
    K = np.asarray(K)
    xy = np.asarray(xy)
    return np.stack([(xy[:, 0] - K[0, 2]) / K[0, 0], (xy[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(xy))], 1)


def project_points(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points `X [N, 3]` -> pixels `[N, 2]` of the pinhole `K` (3x3); `Camera.project` for a Camera.
    Points at z = 0 give inf/nan: callers keep the ones in front."""
    K = np.asarray(K)
    X = np.asarray(X)
    return np.stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]], 1)


def qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) to a 3x3 rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix to a unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    K = np.array(
        [
            [R[0, 0] - R[1, 1] - R[2, 2], 0, 0, 0],
            [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], 0, 0],
            [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], 0],
            [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
        ]
    ) / 3.0
    vals, vecs = np.linalg.eigh(K)
    q = vecs[[3, 0, 1, 2], np.argmax(vals)]
    return -q if q[0] < 0 else q


def mean_focal(K: np.ndarray) -> float:
    """(fx + fy) / 2 of a pinhole K: the focal that turns a threshold in pixels into one in rays or angles."""
    return 0.5 * (float(K[0, 0]) + float(K[1, 1]))


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates of a world-to-camera pose."""
    return -np.asarray(R).T @ np.asarray(t)


def pose_errors(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[float, float]:
    """(translation error = distance between camera centres, rotation error in degrees of R_est R_gt^T)."""
    dt = float(np.linalg.norm(camera_center(R_est, t_est) - camera_center(R_gt, t_gt)))
    cos = (np.trace(np.asarray(R_est) @ np.asarray(R_gt).T) - 1.0) / 2.0
    return dt, float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def view_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle in degrees between the optical axes of two cameras (world-to-camera rotations)."""
    return float(np.degrees(np.arccos(np.clip(np.asarray(R_a)[2] @ np.asarray(R_b)[2], -1.0, 1.0))))


def scene_depth_from_poses(Rs: np.ndarray, ts: np.ndarray, min_angle_deg: float = 5.0, max_cameras: int = 256
                           ) -> float | None:
    """Typical distance from the cameras to what they look at, from poses alone: the median, over camera pairs
    whose optical axes differ by `min_angle_deg`..120 deg, of where the two axes pass closest (distance along
    each axis, both in front). None when no pair converges (e.g. all axes parallel).

    Rs [N, 3, 3], ts [N, 3] world-to-camera; at most `max_cameras` evenly spaced cameras are used (O(n^2)).
    Sets the scale of everything that must not assume metres or a room: covisibility's depth sampling,
    scene-relative error thresholds.
    """
    Rs, ts = np.asarray(Rs, np.float64).reshape(-1, 3, 3), np.asarray(ts, np.float64).reshape(-1, 3)
    keep = np.unique(np.linspace(0, len(Rs) - 1, min(len(Rs), max_cameras)).round().astype(int)) if len(Rs) else []
    Rs, ts = Rs[keep], ts[keep]
    c = -np.einsum("nji,nj->ni", Rs, ts)  # centres
    a = Rs[:, 2, :]  # unit optical axes
    # closest points c_i + s a_i, c_j + u a_j: solve [1 -b; b -1] [s u] = [a_i.w, a_j.w], w = c_j - c_i
    b = a @ a.T
    w = c[None, :, :] - c[:, None, :]
    d, e = np.einsum("ik,ijk->ij", a, w), np.einsum("jk,ijk->ij", a, w)
    den = 1.0 - b**2
    ok = (b < np.cos(np.radians(min_angle_deg))) & (b > np.cos(np.radians(120.0)))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (d - b * e) / den
        u = (b * d - e) / den
    ok &= (s > 0) & (u > 0)
    return float(np.median(s[ok])) if ok.any() else None
