"""Lifting 2D map matches to 3D world points through the map image's stored depth.

Map pixels are given in the stored RGB image's grid; the depth map may be stored smaller (micro: 70 px),
so positions are carried into the depth grid through the two cameras, depth is interpolated there and
the ray of the RGB pixel is scaled by it. Depth is z-depth in metres, 0 = invalid.
"""

from __future__ import annotations

import numpy as np
from imloc.core.config import merge_conf
from imloc.core.geometry import Camera

default_conf = {
    "interpolation": "bilinear",  # "bilinear" (subpixel positions) or "nearest" (positions on the grid)
    "require_all_neighbours": True,  # bilinear: drop a match unless all 4 neighbours have valid depth
    "max_depth_ratio": None,  # bilinear: drop if max/min of the 4 neighbours exceeds this (depth edge)
}


def rgb_to_depth_grid(xy: np.ndarray, rgb_camera: Camera, depth_camera: Camera) -> np.ndarray:
    """Map pixel positions of the RGB grid to the depth grid (same viewpoint, different intrinsics)."""
    Kr, Kd = rgb_camera.K, depth_camera.K
    x = (xy[:, 0] - Kr[0, 2]) * (Kd[0, 0] / Kr[0, 0]) + Kd[0, 2]
    y = (xy[:, 1] - Kr[1, 2]) * (Kd[1, 1] / Kr[1, 1]) + Kd[1, 2]
    return np.stack([x, y], axis=1)


def sample_depth(depth: np.ndarray, xy: np.ndarray, conf: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth at positions `xy [M, 2]` of the depth grid -> (z [M] float32, valid [M] bool).

    Positions inside the image area (pixel centres at integers, so [-0.5, W - 0.5]) are accepted;
    those in the outer half pixel use the border value. With `require_all_neighbours`, one invalid
    neighbour drops the match: interpolating across a hole or a depth edge invents geometry.
    """
    conf = merge_conf(default_conf, conf, "lifting", name="lifting")
    h, w = depth.shape
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5) & np.isfinite(x) & np.isfinite(y)
    x = np.clip(np.nan_to_num(x), 0, w - 1)
    y = np.clip(np.nan_to_num(y), 0, h - 1)
    if conf["interpolation"] == "nearest":
        z = depth[np.rint(y).astype(np.intp), np.rint(x).astype(np.intp)].astype(np.float32)
        return np.where(inside, z, 0).astype(np.float32), inside & (z > 0)
    if conf["interpolation"] != "bilinear":
        raise ValueError(f"unknown interpolation {conf['interpolation']!r}")
    x0 = np.minimum(np.floor(x).astype(np.intp), max(w - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.intp), max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = x - x0, y - y0
    d = np.stack([depth[y0, x0], depth[y0, x1], depth[y1, x0], depth[y1, x1]], axis=1).astype(np.float64)
    wgt = np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], axis=1)
    ok = d > 0
    if conf["require_all_neighbours"]:
        valid = ok.all(axis=1)
    else:  # renormalise over the valid neighbours that carry weight
        wgt = wgt * ok
        valid = wgt.sum(axis=1) > 1e-6
    if conf["max_depth_ratio"]:
        dmax = np.where(ok, d, 0).max(axis=1)
        dmin = np.where(ok, d, np.inf).min(axis=1)
        valid &= dmax <= conf["max_depth_ratio"] * dmin
    z = (wgt * d).sum(axis=1) / np.maximum(wgt.sum(axis=1), 1e-12)
    valid &= inside
    return np.where(valid, z, 0).astype(np.float32), valid


def unproject(xy: np.ndarray, z: np.ndarray, camera: Camera, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Pixels `xy [M, 2]` of `camera` with z-depth `z [M]` -> world points `[M, 3]` (pose world-to-camera)."""
    xy = np.asarray(xy, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    cam = camera.unproject(xy) * z[:, None]
    return (cam - np.asarray(t, dtype=np.float64)) @ np.asarray(R, dtype=np.float64)  # R^T (x - t), row-wise


def lift(
    map_xy: np.ndarray,
    depth: np.ndarray,
    rgb_camera: Camera,
    depth_camera: Camera,
    R: np.ndarray,
    t: np.ndarray,
    conf: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Map pixels `[M, 2]` (RGB grid) -> (world points `[M, 3]` float64, valid `[M]` bool).

    Points of invalid matches are NaN; callers keep `points[valid]`.
    """
    map_xy = np.asarray(map_xy, dtype=np.float64).reshape(-1, 2)
    z, valid = sample_depth(depth, rgb_to_depth_grid(map_xy, rgb_camera, depth_camera), conf)
    points = unproject(map_xy, z, rgb_camera, R, t)
    points[~valid] = np.nan
    return points, valid
