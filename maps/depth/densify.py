"""Writing triangulated keypoint depths into a map's depth grid.

The runtime lifts a match bilinearly and drops it unless all 4 depth neighbours are valid, and the map
keypoints it matches are detected again on the stored (resized, compressed) RGB, so they do not sit on the
keypoints that were triangulated. Depth only at the keypoints' own cells therefore loses most matches.
Two fills:

- `cells`: each depth cell gets the median depth of the keypoints inside it; nothing else is filled.
- `mesh` (default): a Delaunay triangulation of the keypoints in the depth grid, inverse depth
  interpolated linearly inside each triangle (exact for planar surfaces). Edge-aware: a triangle is filled
  only when its longest edge is at most `max_edge` (in pixels of the original image) and its vertex depths
  agree within `max_depth_ratio` (a triangle spanning a depth edge would invent a surface between two);
  cells outside every accepted triangle keep the median of their own keypoints. Rasterised with OpenCV
  (one call per triangle). An image with few covisible views gets a longer edge (`few_views`,
  `max_edge_few_views`): its keypoints rest on 1-3 other photos and lie far apart.
"""

from __future__ import annotations

import cv2
import numpy as np
from imloc.core.config import merge_conf

default_conf = {
    "fill": "mesh",  # mesh | cells
    "max_edge": 48.0,  # pixels of the original image
    "max_depth_ratio": 1.25,
    # an image with at most `few_views` covisible views (a few photos of a place) and at least `few_views_min_keypoints`
    # triangulated keypoints fills triangles up to `max_edge_few_views`: its keypoints lie far apart. 96 px took
    # castle-sparse2 micro 8.16 -> 6.24 cm (-1.02 cm paired over 3 seeds) and templeRing-sparse3 full 0.28 -> 0.23 cm,
    # where it costs dense images (castle micro +0.17 cm, castle at 3072 px full +0.19 cm paired); an image left
    # with fewer keypoints than the fallback's 300 has too few right ones to bridge (mic-sparse8's, 72: false accepts
    # 0.3 -> 1.7 at micro). docs/RESULTS.md, "Sparse captures"; no dense set's image has under 3 views
    "few_views": 3,
    "few_views_min_keypoints": 300,
    "max_edge_few_views": 96.0,
}


def max_edge_for(conf: dict, num_covisible: int, num_keypoints: int) -> float:
    """The fill's longest triangle edge (pixels of the original image) for an image with `num_covisible` views and
    `num_keypoints` triangulated keypoints."""
    few = num_covisible <= conf["few_views"] and num_keypoints >= conf["few_views_min_keypoints"]
    return conf["max_edge_few_views"] if few else conf["max_edge"]


def cell_medians(xy: np.ndarray, depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Median depth of the points inside each cell of a `height` x `width` grid (pixel centres at integers)."""
    grid = np.zeros((height, width), np.float32)
    cx, cy = np.rint(xy[:, 0]).astype(np.int64), np.rint(xy[:, 1]).astype(np.int64)
    ok = (cx >= 0) & (cx < width) & (cy >= 0) & (cy < height) & (depth > 0)
    cell, z = cy[ok] * width + cx[ok], depth[ok]
    if len(cell) == 0:
        return grid
    order = np.lexsort((z, cell))
    cell, z = cell[order], z[order]
    starts = np.r_[0, np.nonzero(np.diff(cell))[0] + 1]
    counts = np.diff(np.r_[starts, len(cell)])
    lo, hi = starts + (counts - 1) // 2, starts + counts // 2
    grid.ravel()[cell[starts]] = 0.5 * (z[lo] + z[hi])
    return grid


def mesh_fill(xy: np.ndarray, depth: np.ndarray, width: int, height: int, max_edge: float,
              max_depth_ratio: float) -> np.ndarray:
    """Piecewise-planar fill (inverse depth linear in the image) of the accepted Delaunay triangles."""
    x, y = xy[:, 0], xy[:, 1]
    keep = (depth > 0) & (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)
    pts, z = xy[keep].astype(np.float32), depth[keep]
    pts, first = np.unique(pts, axis=0, return_index=True)
    z = z[first]
    grid = np.zeros((height, width), np.float32)
    if len(pts) < 3:
        return grid
    subdiv = cv2.Subdiv2D((-2, -2, width + 4, height + 4))
    subdiv.insert([(float(x), float(y)) for x, y in pts])
    tri = np.asarray(subdiv.getTriangleList(), np.float64).reshape(-1, 3, 2)
    # Triangles come back as coordinates: map them to our points (those touching the virtual corners miss).
    keys = _coord_keys(pts)
    order = np.argsort(keys)
    tkeys = _coord_keys(tri.reshape(-1, 2).astype(np.float32))
    pos = np.minimum(np.searchsorted(keys[order], tkeys), len(keys) - 1)
    vid = np.where(keys[order][pos] == tkeys, order[pos], -1).reshape(-1, 3)
    tri, vid = tri[(vid >= 0).all(1)], vid[(vid >= 0).all(1)]
    edges = np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=2).max(1)
    zt = z[vid]
    good = (edges <= max_edge) & (zt.max(1) <= max_depth_ratio * zt.min(1))
    tri, vid = tri[good], vid[good]
    if len(tri) == 0:
        return grid
    # Triangle id per cell (0 = none), then barycentric interpolation of inverse depth, vectorised.
    owner = np.zeros((height, width), np.int32)
    shift = 4
    for k, t in enumerate(np.rint(tri * (1 << shift)).astype(np.int32)):
        cv2.fillConvexPoly(owner, t, k + 1, lineType=cv2.LINE_8, shift=shift)
    cy, cx = np.nonzero(owner)
    k = owner[cy, cx] - 1
    A, B, C = tri[k, 0], tri[k, 1], tri[k, 2]
    det = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * (B[:, 1] - A[:, 1])
    l1 = ((cx - A[:, 0]) * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * (cy - A[:, 1])) / det
    l2 = ((B[:, 0] - A[:, 0]) * (cy - A[:, 1]) - (cx - A[:, 0]) * (B[:, 1] - A[:, 1])) / det
    # Rasterised border cells may sit just outside their triangle: its plane extrapolates them (exact for a
    # plane, and the cell is within a pixel of the triangle).
    lam = np.stack([1 - l1 - l2, l1, l2], 1)
    inv = (lam / zt[good][k]).sum(1)
    with np.errstate(divide="ignore"):
        grid[cy, cx] = np.where(inv > 0, 1.0 / inv, 0.0).astype(np.float32)
    return grid


def _coord_keys(xy: np.ndarray) -> np.ndarray:
    """One uint64 per float32 (x, y) pair: exact identity of points passed through Subdiv2D."""
    xy = np.ascontiguousarray(xy, np.float32)
    return (xy[:, 0].view(np.uint32).astype(np.uint64) << np.uint64(32)) | xy[:, 1].view(np.uint32).astype(np.uint64)


def merge(conf: dict | None) -> dict:
    """Options with defaults filled in (strict, key paths `densify.*`)."""
    return merge_conf(default_conf, conf, "densify", name="densify")


def keypoints_to_grid(xy: np.ndarray, depth: np.ndarray, width: int, height: int, conf: dict | None = None,
                      scale: float = 1.0) -> np.ndarray:
    """float32 [height, width] depth grid from keypoints `xy [K, 2]` (grid pixels) with depth [K] (0 = none).

    `scale`: original-image pixels per grid pixel (so `max_edge` keeps its meaning at any grid size). The caller
    that knows the image's covisible views puts `max_edge_for`'s edge into `conf["max_edge"]`.
    """
    conf = merge(conf)
    xy, depth = np.asarray(xy, np.float64).reshape(-1, 2), np.asarray(depth, np.float64).ravel()
    cells = cell_medians(xy, depth, width, height)
    if conf["fill"] == "cells":
        return cells
    if conf["fill"] != "mesh":
        raise ValueError(f"unknown depth fill {conf['fill']!r} (mesh | cells)")
    mesh = mesh_fill(xy, depth, width, height, conf["max_edge"] / scale, conf["max_depth_ratio"])
    return np.where(mesh > 0, mesh, cells)
