"""Structureless baselines: no 3D map at all, only the map images' poses (and their features).

- `top_retrieved_pose`: the pose of the best retrieved map image.
- `interpolate_relative_poses`: per retrieved map image an essential matrix (pycolmap LO-RANSAC and
  refinement) gives the query's rotation and the direction from that map camera to the query
  camera; rotations are averaged (chordal L2 mean, weighted by inliers) and the camera centre is the
  least-squares intersection of the map cameras' rays, chosen robustly over ray pairs (a ray is an
  inlier when the centre lies within `ray_inlier_deg` of it). This is the relative-pose interpolation of
  the structureless localization literature (e.g. Zhou et al., "To Learn or Not to Learn", ICRA 2020).
"""

from __future__ import annotations

import itertools

import numpy as np
import pycolmap
from imloc.core.config import merge_conf
from imloc.core.geometry import Camera, camera_center
from imloc.tools.baselines.structure import pycolmap_camera

default_conf = {
    "max_epipolar_px": 2.0,  # essential-matrix RANSAC threshold (px)
    "min_inliers": 20,  # a map image with fewer essential-matrix inliers gives no ray
    "ray_inlier_deg": 10.0,
    "min_ray_angle_deg": 2.0,  # two rays closer than this cannot fix the centre
    "confidence": 0.9999,
}


def top_retrieved_pose(map_frame) -> dict:
    return {"status": "ok", "R": np.asarray(map_frame.R), "t": np.asarray(map_frame.t), "num_rays": 0}


def relative_pose(query_xy: np.ndarray, map_xy: np.ndarray, query_camera: Camera, map_camera: Camera,
                  conf: dict) -> tuple[np.ndarray, np.ndarray, int] | None:
    """(R_rel, t_rel unit, inliers) with x_query = R_rel x_map + s t_rel, or None: pycolmap's essential-matrix
    LO-RANSAC (tangent Sampson error) then a non-linear refinement on its inliers."""
    if len(query_xy) < max(5, conf["min_inliers"]):
        return None
    options = pycolmap.RANSACOptions()
    options.max_error = float(conf["max_epipolar_px"])
    options.confidence = float(conf["confidence"])
    options.random_seed = 0
    m, q = np.asarray(map_xy, np.float64), np.asarray(query_xy, np.float64)
    cam_m, cam_q = pycolmap_camera(map_camera), pycolmap_camera(query_camera)
    ret = pycolmap.estimate_relative_pose(cam_m, m, cam_q, q, options)
    if ret is None or ret["num_inliers"] < conf["min_inliers"]:
        return None
    refined = pycolmap.refine_relative_pose(ret["cam2_from_cam1"], cam_m, m, cam_q, q, ret["inlier_mask"])
    pose = (refined or ret)["cam2_from_cam1"]
    t = np.asarray(pose.translation, np.float64)
    return np.asarray(pose.rotation.matrix()), t / np.linalg.norm(t), int(ret["num_inliers"])


def interpolate_relative_poses(relative: list[tuple[object, np.ndarray, np.ndarray, int]], conf: dict | None = None
                               ) -> dict:
    """Query pose from [(map frame, R_rel, t_rel, inliers)]. Status `ok` with >= 2 consistent rays;
    `one_ray` (rotation estimated, centre = that map camera's) or `no_relative_pose` otherwise."""
    conf = merge_conf(default_conf, conf, "baseline.structureless", name="baseline")
    if not relative:
        return {"status": "no_relative_pose", "R": None, "t": None, "num_rays": 0}
    rotations = [R_rel @ f.R for f, R_rel, _, _ in relative]
    weights = np.array([n for *_, n in relative], dtype=np.float64)
    centers = np.array([camera_center(f.R, f.t) for f, *_ in relative])
    # direction map camera -> query camera: the query centre in map-camera coordinates is -R_rel^T t_rel
    dirs = np.array([f.R.T @ (-R_rel.T @ t) for f, R_rel, t, _ in relative])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    best_center, best_inliers = None, np.zeros(len(relative), bool)
    for a, b in itertools.combinations(range(len(relative)), 2):
        if np.degrees(np.arccos(np.clip(dirs[a] @ dirs[b], -1, 1))) < conf["min_ray_angle_deg"]:
            continue
        center = _intersect_rays(centers[[a, b]], dirs[[a, b]], weights[[a, b]])
        inliers = _ray_angles(center, centers, dirs) < conf["ray_inlier_deg"]
        if inliers.sum() > best_inliers.sum() or (inliers.sum() == best_inliers.sum() and
                                                 weights[inliers].sum() > weights[best_inliers].sum()):
            best_center, best_inliers = center, inliers
    if best_center is None or best_inliers.sum() < 2:
        R = rotations[int(np.argmax(weights))]
        return {"status": "one_ray", "R": R, "t": -R @ centers[int(np.argmax(weights))], "num_rays": len(relative)}
    center = _intersect_rays(centers[best_inliers], dirs[best_inliers], weights[best_inliers])
    R = _mean_rotation([r for r, ok in zip(rotations, best_inliers) if ok], weights[best_inliers])
    return {"status": "ok", "R": R, "t": -R @ center, "num_rays": int(best_inliers.sum())}


def _intersect_rays(origins: np.ndarray, dirs: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Point minimising the weighted squared distances to the rays."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for o, d, w in zip(origins, dirs, weights):
        P = np.eye(3) - np.outer(d, d)
        A += w * P
        b += w * P @ o
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _ray_angles(point: np.ndarray, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    v = point - origins
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    return np.degrees(np.arccos(np.clip(np.sum(v * dirs, axis=1), -1, 1)))


def _mean_rotation(rotations: list[np.ndarray], weights: np.ndarray) -> np.ndarray:
    """Chordal L2 mean: the rotation nearest (Frobenius) to the weighted sum."""
    U, _, Vt = np.linalg.svd(sum(w * R for R, w in zip(rotations, weights)))
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt
