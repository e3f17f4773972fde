"""Which map images to match each map image with: by pose (shared view volume, viewing angle, parallax)
and, where global descriptors exist, by retrieval similarity.

Shared view volume: a grid of the image's pixel rays is sampled at log-spaced depths over `depth_range`
(default: `DEPTH_RANGE_FACTOR` around the scene depth the poses imply, `geometry.scene_depth_from_poses`, so a
room, an object at arm's length, a courtyard and a scene without metric scale are all sampled where they are;
map building probes it by triangulation where the poses do not tell it, `pipeline.scene_depth_range`);
the overlap with another view is the fraction of those points it sees (in front, inside its image). A view
must see at least `min_overlap` of them, look within `max_view_angle_deg` of the same direction, and see the
shared points under a median parallax of at least `min_parallax_deg` (a too short baseline fixes no depth).
Candidates rank by overlap x min(1, parallax / `good_parallax_deg`) (depth error shrinks as parallax grows),
times the descriptor cosine similarity when descriptors are given.

Wide baselines (a few photos of a place): a view whose list holds fewer than `min_covisible` views is scored again
with `FALLBACK_SAMPLES_FACTOR` x finer sampling and any overlap at all, and the best of those fill its list up to
`min_covisible` (still within `max_view_angle_deg` and above `min_parallax_deg`). Without it an image of a narrow
camera around an object at 45-65 deg steps sees too few of the coarse samples in any other view, gets no covisible
view and so no depth (templeRing-sparse3: 3 of 8 map images). Dense captures give every view at least 3 (every
development set): their lists never change.

Candidates come from a spatial index (`method="index"`, the default): a uniform grid over the camera centres
with cells of `max_distance` (default `DISTANCE_FACTOR` x the far sampling depth), so each image scores only the
views in the 27 cells around its own whose centre lies within `max_distance` and whose axis passes the angle test:
O(N x neighbours) instead of O(N^2). The cut-off is a locality assumption: a view farther than that sees the
sampled volume at under 1/2.7 of the target's scale (fine matching fails there anyway); on every scene of the
project no selected view lies beyond 0.37 x far (2.73 x at a misfit depth range), and `method="exact"` (all
views, the original quadratic scan) gives the same lists there (tests/test_mapping_covisibility_index.py).
"""

from __future__ import annotations

import warnings

import numpy as np
from imloc.core.config import merge_conf
from imloc.core.errors import InputError
from imloc.core.geometry import Camera, camera_center, scene_depth_from_poses

default_conf = {
    "max_covisible": 20,  # matched views per image (the method uses up to 50); 6 or 10 localize worse on s25
    "min_covisible": 2,  # fewer pass the tests: fill up from finer sampling at any overlap (module doc)
    "depth_range": None,  # (near, far) in the poses' unit; None: from the poses (see module doc)
    "samples": (8, 6, 6),  # pixel grid columns, rows, depths
    "min_overlap": 0.1,
    "max_view_angle_deg": 70.0,
    "min_parallax_deg": 1.0,
    "good_parallax_deg": 8.0,  # ranking: overlap x min(1, parallax / this); depth error falls with parallax
    "method": "index",  # index: candidates from a grid over camera centres (sub-quadratic); exact: all views
    "max_distance": None,  # index: candidate centres within this of the target's; None: DISTANCE_FACTOR x far
}
# Index radius = this x the far sampled depth (7-Scenes: 20 m, the whole room). A view farther away is >= 2.7 x far
# from every sampled point (corner rays <= 1.3 x far), so it sees them at under 1/2.7 of the target's scale. On the
# project's scenes (7-Scenes s25, castle, templeRing, mic, the synthetic room) no selected view lies beyond
# 0.37 x far at their own depth range, 2.73 x far at a misfit one (castle at the 0.5-8 m fallback).
DISTANCE_FACTOR = 4.0
# Sampled depths span scene depth / 4 .. x 4: on 7-Scenes (1.27 m from the poses) that is 0.32-5.1 m, the room
DEPTH_RANGE_FACTOR = 4.0
FALLBACK_SAMPLES_FACTOR = 2  # views short of min_covisible are scored on 2 x 2 x 2 = 8x the samples
FALLBACK_DEPTH_RANGE = (0.5, 8.0)  # neither poses nor a probe give the depth: the indoor range this module assumed


def depth_range_from_poses(Rs: np.ndarray, ts: np.ndarray) -> tuple[float, float] | None:
    """(near, far) to sample view volumes at: DEPTH_RANGE_FACTOR around the poses' scene depth; None when the
    poses do not tell it (no two optical axes converge, e.g. a walk looking out at the walls)."""
    d = scene_depth_from_poses(Rs, ts)
    return None if d is None else (d / DEPTH_RANGE_FACTOR, d * DEPTH_RANGE_FACTOR)


def fallback_depth_range() -> tuple[float, float]:
    warnings.warn("covisibility: neither the poses nor a probe triangulation give the scene depth; sampling "
                  f"{FALLBACK_DEPTH_RANGE[0]}-{FALLBACK_DEPTH_RANGE[1]} (metres of a room; set it with "
                  "`imloc pack --covisible-depths NEAR FAR` or covisibility.depth_range)", stacklevel=3)
    return FALLBACK_DEPTH_RANGE


def view_points(camera: Camera, R: np.ndarray, t: np.ndarray, conf: dict) -> np.ndarray:
    """World points [S, 3] sampling the view volume of one camera."""
    nx, ny, nz = conf["samples"]
    xs = (np.arange(nx) + 0.5) / nx * camera.width - 0.5
    ys = (np.arange(ny) + 0.5) / ny * camera.height - 0.5
    zs = np.geomspace(*conf["depth_range"], nz)
    gx, gy = np.meshgrid(xs, ys)
    rays = camera.unproject(np.stack([gx.ravel(), gy.ravel()], 1))
    cam = (rays[None] * zs[:, None, None]).reshape(-1, 3)
    return (cam - t) @ R


def covisible_images(cameras: list[Camera], poses: list[tuple[np.ndarray, np.ndarray]], conf: dict | None = None,
                     descriptors: np.ndarray | None = None, targets: list[int] | None = None) -> dict[int, list[int]]:
    """{target index: covisible indices, best first} for the images in `targets` (default all).

    cameras [N], poses [N] world-to-camera (R, t); descriptors [N, D] L2-normalised or None.
    """
    conf = merge_conf(default_conf, conf, "covisibility", name="covisibility")
    n = len(cameras)
    if len(poses) != n or (descriptors is not None and len(descriptors) != n):
        raise InputError(f"covisibility: {n} cameras, {len(poses)} poses, "
                         f"{'no' if descriptors is None else len(descriptors)} descriptors")
    Rs = np.array([np.asarray(R, np.float64) for R, _ in poses]).reshape(n, 3, 3)
    ts = np.array([np.asarray(t, np.float64) for _, t in poses]).reshape(n, 3)
    centers = np.array([camera_center(R, t) for R, t in zip(Rs, ts)]).reshape(n, 3)
    if conf["depth_range"] is None:  # map building resolves it first (mapping.pipeline.scene_depth_range)
        conf["depth_range"] = depth_range_from_poses(Rs, ts) or fallback_depth_range()
    near, far = (float(v) for v in conf["depth_range"])
    if not (np.isfinite(near) and np.isfinite(far) and 0 < near < far):
        raise InputError(f"covisibility depth_range must be 0 < near < far, got {conf['depth_range']}")
    axes = Rs[:, 2, :]  # optical axes in the world
    cos_view = np.cos(np.radians(conf["max_view_angle_deg"]))
    Ks = np.array([c.K for c in cameras]).reshape(n, 3, 3)
    sizes = np.array([(c.width, c.height) for c in cameras], np.float64).reshape(n, 2)
    if conf["method"] == "exact":
        find = _AllViews(axes, cos_view)
    elif conf["method"] == "index":
        radius = conf["max_distance"]
        radius = DISTANCE_FACTOR * far if radius is None else float(radius)
        if not (np.isfinite(radius) and radius > 0):
            raise InputError(f"covisibility max_distance must be positive, got {conf['max_distance']}")
        find = ViewIndex(centers, axes, radius, cos_view)
    else:
        raise InputError(f"covisibility method must be 'index' or 'exact', got {conf['method']!r}")
    geometry = (Rs, ts, centers, Ks, sizes)
    fine = {**conf, "samples": tuple(FALLBACK_SAMPLES_FACTOR * k for k in conf["samples"]), "min_overlap": 1e-9}
    out: dict[int, list[int]] = {}
    for i in range(n) if targets is None else targets:
        cand = find(i)
        scores = _scores(i, cand, cameras[i], geometry, conf, descriptors)
        order = np.argsort(-scores, kind="stable")  # cand ascends, so ties keep index order
        out[i] = [int(cand[j]) for j in order[: conf["max_covisible"]] if scores[j] > 0]
        if len(out[i]) < conf["min_covisible"]:  # wide baselines: finer samples, any overlap (module doc)
            scores = _scores(i, cand, cameras[i], geometry, fine, descriptors)
            more = [int(cand[j]) for j in np.argsort(-scores, kind="stable") if scores[j] > 0]
            out[i] += [j for j in more if j not in out[i]][: conf["min_covisible"] - len(out[i])]
    return out


def _scores(i: int, cand: np.ndarray, camera: Camera, geometry: tuple, conf: dict,
            descriptors: np.ndarray | None) -> np.ndarray:
    """Scores [C] of the candidate views `cand` for view `i` (0: fails a test): overlap x parallax gain (x the
    descriptor similarity)."""
    Rs, ts, centers, Ks, sizes = geometry
    pts = view_points(camera, Rs[i], ts[i], conf)
    ri = pts - centers[i]
    ri /= np.linalg.norm(ri, axis=1, keepdims=True)
    x = np.einsum("cij,sj->csi", Rs[cand], pts) + ts[cand][:, None]  # [C, S, 3] in each candidate
    z = np.maximum(x[..., 2], 1e-9)
    px = Ks[cand, 0, 0][:, None] * x[..., 0] / z + Ks[cand, 0, 2][:, None]
    py = Ks[cand, 1, 1][:, None] * x[..., 1] / z + Ks[cand, 1, 2][:, None]
    vis = (x[..., 2] > 0) & (px >= -0.5) & (py >= -0.5)
    vis &= (px <= sizes[cand, :1] - 0.5) & (py <= sizes[cand, 1:] - 0.5)
    overlap = vis.mean(axis=1)
    rj = pts[None] - centers[cand][:, None]
    rj /= np.linalg.norm(rj, axis=2, keepdims=True)
    angle = np.arccos(np.clip(np.einsum("si,csi->cs", ri, rj), -1, 1))
    with warnings.catch_warnings():  # candidates seeing none of the points have no parallax (NaN)
        warnings.simplefilter("ignore", RuntimeWarning)
        parallax = np.nanmedian(np.where(vis, angle, np.nan), axis=1) if len(cand) else np.zeros(0)
    good = (overlap >= conf["min_overlap"]) & (np.nan_to_num(parallax) >= np.radians(conf["min_parallax_deg"]))
    gain = np.minimum(1.0, np.nan_to_num(parallax) / np.radians(conf["good_parallax_deg"]))
    scores = np.where(good, overlap * gain, 0.0)
    if descriptors is not None:
        scores *= np.clip(descriptors[cand] @ descriptors[i], 0, None)
    return scores


class _AllViews:
    """Candidates of the exact method: every other view whose axis passes the angle test (O(N) per image)."""

    def __init__(self, axes: np.ndarray, cos_view: float):
        self.axes, self.cos_view = axes, cos_view

    def __call__(self, i: int) -> np.ndarray:
        return np.nonzero((self.axes @ self.axes[i] >= self.cos_view) & (np.arange(len(self.axes)) != i))[0]


class ViewIndex:
    """Views near a view: a uniform grid over camera centres (cells of `radius`), then the viewing-direction test.

    centers [N, 3], axes [N, 3] unit optical axes (world). `index(i)` -> ascending int64 indices j != i with
    |c_j - c_i| <= radius and axis_j . axis_i >= cos_view, from the 27 cells around c_i only (`self(i)`).
    """

    def __init__(self, centers: np.ndarray, axes: np.ndarray, radius: float, cos_view: float):
        self.centers, self.axes, self.radius, self.cos_view = centers, axes, float(radius), cos_view
        cells = np.floor(centers / self.radius).astype(np.int64)
        self.cells = cells
        # cell key -> member indices: sorted-cell index (np.unique) instead of a per-image Python loop
        keys, inverse = np.unique(cells, axis=0, return_inverse=True)
        order = np.argsort(inverse.reshape(-1), kind="stable")  # members of a cell in ascending index order
        bounds = np.searchsorted(inverse.reshape(-1)[order], np.arange(len(keys) + 1))
        self._members = {tuple(k): order[bounds[c] : bounds[c + 1]] for c, k in enumerate(keys.tolist())}
        self._offsets = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]

    def __call__(self, i: int) -> np.ndarray:
        x, y, z = self.cells[i].tolist()
        empty = np.zeros(0, np.int64)
        near = np.sort(np.concatenate([self._members.get((x + a, y + b, z + c), empty) for a, b, c in self._offsets]))
        d2 = ((self.centers[near] - self.centers[i]) ** 2).sum(axis=1)
        keep = (d2 <= self.radius**2) & (self.axes[near] @ self.axes[i] >= self.cos_view) & (near != i)
        return near[keep]
