"""One map image's depth completed from its covisible images' depth (known poses): depth transfer across views.

Per-image triangulation leaves a cell empty where the image's own keypoints are too far apart to bridge, and with
few views each keypoint's depth rests on one or two matches. A covisible image often has depth there (its keypoints,
its fill). Two steps, over up to `max_views` covisible images (best first):

- `consistent_mean`: each cell with depth is averaged with the views whose depth agrees with it (its point projected
  into the view, the view's depth sampled there and its point projected back: within `max_px` cells and
  `tolerance`). Alone it moved mic-sparse8 full 8.43 -> 8.17 cm (14 queries better, 3 worse; changes under 0.2 %);
  averaging with the nearest-cell splats instead lost on dense castle (micro 2.60 -> 3.54 cm).
- `splat`: each view's cells as points, seen by this image at its nearest cell (the nearest surface kept); an empty
  cell takes the median of the views' depths when `min_views` of them agree with it within `tolerance`. One view
  alone would put its occlusion edges and wrong cells into the image unchecked.

Measured against a reference: mic-sparse8's map depth differs from the depth the 100-image mic map gives the same
images by 0.72 % (median) with errors correlated over 40-cell blocks, and has depth in 8 % of the cells against 14 %;
with the reference's depth the same queries localize at 4.33 cm instead of 8.43 (docs/RESULTS.md, "Sparse captures").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from imloc.core.config import merge_conf
from imloc.core.errors import InputError
from imloc.core.geometry import Camera
from imloc.maps.depth.triangulation import relative_poses
from imloc.runtime.lifting import sample_depth

default_conf = {
    "max_views": 8,  # covisible images splatted into each image, best first; 0: off
    "min_views": 2,  # splatted depths that must agree for an empty cell to take their median
    "tolerance": 0.02,  # relative depth difference of agreeing views
    "max_view_angle_deg": 90.0,  # views whose optical axis is further from this image's are not used
    "max_px": 1.0,  # a view's depth agrees with a cell's when its point projects back within this many cells
    # only an image with fewer triangulated keypoints of its own is completed: every image (paired over 3 seeds, the
    # nearest 8 views by angle) took mic-sparse8 full 8.43 -> 6.20 cm but cost dense castle (full +0.07 cm, 3072 px
    # full +0.14 cm, 4 / 8 and 2 / 6 queries better / worse); dense castle's images hold 1833-2667 keypoints each,
    # mic-sparse8's 20-1150. At 1500: mic-sparse8 8.31 -> 6.90 cm full (24 better / 5 worse, 8 seeds), 8.79 -> 7.38
    # cm micro (22 / 10), mic micro 1.59 -> 1.40 cm (22 / 11), castle-sparse2 full 4.64 -> 3.29 cm (5 / 1) but micro
    # 6.24 -> 6.87 cm (5 / 3), templeRing-sparse3 micro 3 / 7 (0.64 -> 0.62 cm), castle (both sizes), the room
    # unchanged, 7-Scenes s25 and templeRing ties; 1000 left mic-sparse8 full at 8.09 cm (docs/RESULTS.md, "Sparse
    # captures", "Depth from the covisible images")
    "below_keypoints": 1500,
}


def merge(conf: dict | None) -> dict:
    """Options with defaults filled in (strict, key paths `completion.*`)."""
    return merge_conf(default_conf, conf, "completion", name="completion")


def check(conf: dict) -> None:
    """InputError naming the option unless max_views >= 0, min_views >= 1 and 0 < tolerance < 1."""
    if conf["max_views"] < 0 or conf["min_views"] < 1 or not 0 < conf["tolerance"] < 1:
        raise InputError(f"mapping.completion needs max_views >= 0 (0: off), min_views >= 1 and 0 < tolerance < 1; "
                         f"got max_views {conf['max_views']}, min_views {conf['min_views']}, tolerance "
                         f"{conf['tolerance']}")


def _relative(R, t, R_v, t_v) -> tuple[np.ndarray, np.ndarray]:
    """(R_rel, t_rel): the camera (R, t) to the view (R_v, t_v), world-to-camera poses (`relative_poses`, one view)."""
    R_rel, t_rel = relative_poses(np.asarray(R, np.float64), np.asarray(t, np.float64),
                                  np.asarray(R_v, np.float64)[None], np.asarray(t_v, np.float64)[None])
    return R_rel[0], t_rel[0]


def splat(depth: np.ndarray, camera: Camera, R: np.ndarray, t: np.ndarray, target: Camera, R_t: np.ndarray,
          t_t: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """float64 [h, w] (`shape`): the valid cells of `depth` (grid of `camera`, world-to-camera R, t) as points, seen
    by the `target` camera (R_t, t_t) at its nearest cell; per cell the nearest point's z-depth, inf where none."""
    h, w = shape
    ys, xs = np.nonzero(depth > 0)
    out = np.full(h * w, np.inf)
    if len(xs) == 0:
        return out.reshape(h, w)
    z = depth[ys, xs].astype(np.float64)
    points = camera.unproject(np.stack([xs, ys], 1).astype(np.float64)) * z[:, None]
    R_rel, t_rel = _relative(R, t, R_t, t_t)
    seen = points @ R_rel.T + t_rel
    seen = seen[seen[:, 2] > 1e-9]
    if len(seen) == 0:
        return out.reshape(h, w)
    xy = np.rint(target.project(seen)).astype(np.int64)
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    np.minimum.at(out, xy[inside, 1] * w + xy[inside, 0], seen[inside, 2])
    return out.reshape(h, w)


def consistent_mean(depth: np.ndarray, camera: Camera, R: np.ndarray, t: np.ndarray, views: Sequence[tuple],
                    tolerance: float, max_px: float) -> np.ndarray:
    """float32 [h, w]: each valid cell of `depth` averaged with the views' depths that agree with it: its point is
    projected into a view, that view's depth sampled there (bilinear, all 4 cells valid) and its point projected
    back; it agrees when it lands within `max_px` cells of the cell and within `tolerance` of its depth."""
    h, w = depth.shape
    ys, xs = np.nonzero(depth > 0)
    if len(xs) == 0:
        return np.asarray(depth, np.float32)
    xy = np.stack([xs, ys], 1).astype(np.float64)
    z = depth[ys, xs].astype(np.float64)
    points = camera.unproject(xy) * z[:, None]
    total, count = z.copy(), np.ones(len(z))
    for d, c, Rv, tv in views:
        R_rel, t_rel = _relative(R, t, Rv, tv)
        seen = points @ R_rel.T + t_rel
        front = seen[:, 2] > 1e-9
        q = c.project(np.where(front[:, None], seen, 1.0))
        dv, ok = sample_depth(d, q)  # the runtime's own lifting rule: bilinear, all 4 cells valid
        back = (c.unproject(q) * dv[:, None] - t_rel) @ R_rel  # the view's point, in this camera
        zb = back[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            px = np.linalg.norm(camera.project(back) - xy, axis=1)
            agree = front & ok & (zb > 0) & (px <= max_px) & (np.abs(zb / z - 1) <= tolerance)
        total[agree] += zb[agree]
        count[agree] += 1
    out = np.asarray(depth, np.float32).copy()
    out[ys, xs] = (total / count).astype(np.float32)
    return out


def complete_depth(depth: np.ndarray, camera: Camera, R: np.ndarray, t: np.ndarray, views: Sequence[tuple],
                   conf: dict | None = None) -> tuple[np.ndarray, int]:
    """(float32 [h, w] depth, cells filled): `depth` (grid of `camera`, world-to-camera R, t; 0 = empty) with
    `views` [(depth, camera, R, t)] of covisible images, best first (the first `max_views`): its cells averaged
    with the views that agree (`consistent_mean`), then its empty cells filled where `min_views` splats agree."""
    conf = merge(conf)
    check(conf)
    depth = np.asarray(depth, np.float32)
    views = list(views)[: conf["max_views"]]
    if len(views) < conf["min_views"]:
        return depth, 0
    stack = np.stack([splat(d, c, Rv, tv, camera, R, t, depth.shape) for d, c, Rv, tv in views])
    own = depth > 0
    out = consistent_mean(depth, camera, R, t, views, conf["tolerance"], conf["max_px"])
    stack[:, own] = np.inf  # only empty cells are completed
    finite = np.isfinite(stack)
    empty = finite.sum(0) >= conf["min_views"]
    if not empty.any():
        return out, 0
    cand = np.where(finite[:, empty], stack[:, empty], np.nan)
    median = np.nanmedian(cand, axis=0)
    agree = (np.abs(cand / median - 1) <= conf["tolerance"]).sum(0)  # nan compares false
    take = agree >= conf["min_views"]
    out.ravel()[np.flatnonzero(empty)[take]] = median[take].astype(np.float32)
    return out, int(take.sum())
