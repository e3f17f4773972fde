"""Per-pixel depth along known rays: 1-DoF triangulation from matches to other posed views.

Every observation links one pixel of the reference image (its ray, z = 1 in the reference camera) to a
bearing in another view. Poses are known, so each observation alone fixes a depth hypothesis (closed form,
zero angular error when the rays are coplanar). Per pixel, every hypothesis is scored against all of the
pixel's observations (inlier: angular error below `inlier_threshold_deg`); the best one is refined by
Gauss-Newton on the scalar depth (confidence-weighted squared tangent-plane errors of its inliers) and kept
when it has more than `min_inliers - 1` inliers. Pixels are grouped by sorting, all pairs of a pixel's
observations are built with repeat/cumsum, and per-pixel reductions use bincount: no loop over pixels.
"""

from __future__ import annotations

import numpy as np
from imloc.core.config import merge_conf

default_conf = {
    "inlier_threshold_deg": 2.0,  # angular error of an inlier (the method's value)
    # set: the inlier angle is atan(px / focal) with data["focal"], the reference camera's focal in pixels, so the
    # rule follows keypoint noise (pixels) at any focal; inlier_threshold_deg is then unused
    "inlier_threshold_px": None,
    "min_inliers": 4,  # keep pixels with more than 3 inlier observations
    "min_parallax_deg": 0.5,  # an observation whose ray is nearly parallel to the pixel's fixes no depth
    "refine_iterations": 5,  # Gauss-Newton steps on the depth
    "min_depth": 1e-3,  # metres: hypotheses closer than this are rejected
    "max_pairs": 4_000_000,  # hypothesis x observation pairs evaluated at once (memory bound)
}


def relative_poses(R_ref: np.ndarray, t_ref: np.ndarray, Rs: np.ndarray, ts: np.ndarray):
    """Reference-camera-to-view poses: x_view = R_rel @ x_ref + t_rel, for world-to-camera poses."""
    R_rel = np.einsum("vij,kj->vik", Rs, R_ref)  # R_v R_ref^T
    t_rel = ts - np.einsum("vij,j->vi", R_rel, t_ref)
    return R_rel, t_rel


def _angles_ok(v: np.ndarray, u: np.ndarray, cos_thr: float) -> np.ndarray:
    """v [.., 3] points in a view's frame, u unit bearings: in front of that view and within the angle."""
    norm = np.linalg.norm(v, axis=-1)
    cos = np.einsum("...i,...i->...", v, u) / np.maximum(norm, 1e-12)
    return (cos > cos_thr) & (v[..., 2] > 0)


def closed_form_depth(a: np.ndarray, b: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Depth d minimising the angle between d * a + b and bearing u ([M, 3] each).

    The points d * a + b span a plane through the view's centre; the angle is smallest where the point lies
    along u projected onto that plane (u_p): d = -((b x u_p) . (a x u_p)) / |a x u_p|^2.
    """
    n = np.cross(a, b)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    up = u - np.einsum("mi,mi->m", u, n)[:, None] * n
    axu, bxu = np.cross(a, up), np.cross(b, up)
    den = np.einsum("mi,mi->m", axu, axu)
    with np.errstate(divide="ignore", invalid="ignore"):
        return -np.einsum("mi,mi->m", bxu, axu) / den


def _tangent_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to each bearing u [M, 3] (and to each other)."""
    helper = np.where(np.abs(u[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(u, e1)


def triangulate_pixels(data: dict, conf: dict | None = None) -> dict:
    """1-DoF triangulation of pixels observed in other views.

    data:
        rays [P, 3]: pixel rays in the reference camera (z = 1, so the depth found is z-depth)
        pixel [M] int: which ray each observation belongs to
        view [M] int: index into R_rel / t_rel
        R_rel [V, 3, 3], t_rel [V, 3]: reference camera -> view (see `relative_poses`)
        bearing [M, 3]: unit bearing of the match in the view's camera frame
        confidence [M]: match confidence in [0, 1]
        focal (optional): the reference camera's focal length in pixels, for `inlier_threshold_px`
    Returns {"depth" [P] float64 (0 = no reliable estimate), "num_inliers" [P] int, "num_observations" [P] int}.
    """
    conf = merge_conf(default_conf, conf, "triangulation", name="triangulation")
    if conf["inlier_threshold_px"] is not None:
        if "focal" not in data:
            raise ValueError("triangulation.inlier_threshold_px needs data['focal'] (pixels)")
        conf = {**conf, "inlier_threshold_deg": float(np.degrees(np.arctan2(conf["inlier_threshold_px"],
                                                                              float(data["focal"]))))}
    rays = np.asarray(data["rays"], np.float64)
    P = len(rays)
    pixel = np.asarray(data["pixel"], np.int64)
    out = {"depth": np.zeros(P), "num_inliers": np.zeros(P, np.int64), "num_observations": np.zeros(P, np.int64)}
    if len(pixel) == 0:
        return out
    R_rel, t_rel = np.asarray(data["R_rel"], np.float64), np.asarray(data["t_rel"], np.float64)
    view = np.asarray(data["view"], np.int64)
    u = np.asarray(data["bearing"], np.float64)
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    w = np.asarray(data["confidence"], np.float64)

    a = np.einsum("mij,mj->mi", R_rel[view], rays[pixel])  # ray direction in the view's frame
    b = t_rel[view]  # reference centre in the view's frame
    d = closed_form_depth(a, b, u)
    # Parallax: angle between the pixel's ray and the observed ray, both in the view's frame.
    cos_par = np.einsum("mi,mi->m", a, u) / np.linalg.norm(a, axis=1)
    usable = np.isfinite(d) & (d > conf["min_depth"]) & (cos_par < np.cos(np.radians(conf["min_parallax_deg"])))
    usable &= _angles_ok(d[:, None] * a + b, u, np.cos(np.radians(conf["inlier_threshold_deg"])))
    keep = np.nonzero(usable)[0]
    np.add.at(out["num_observations"], pixel[keep], 1)
    if len(keep) == 0:
        return out
    order = keep[np.argsort(pixel[keep], kind="stable")]
    pixel, a, b, u, w, d = pixel[order], a[order], b[order], u[order], w[order], d[order]

    best_d = _best_hypotheses(pixel, a, b, u, w, d, P, conf)
    depth = _refine(pixel, a, b, u, w, best_d, conf)
    cos_thr = np.cos(np.radians(conf["inlier_threshold_deg"]))
    ok = _angles_ok(depth[pixel][:, None] * a + b, u, cos_thr)
    n_in = np.bincount(pixel[ok], minlength=P)
    valid = (n_in >= conf["min_inliers"]) & np.isfinite(depth) & (depth > conf["min_depth"])
    out["depth"] = np.where(valid, depth, 0.0)
    out["num_inliers"] = n_in
    return out


def _best_hypotheses(pixel, a, b, u, w, d, P: int, conf: dict) -> np.ndarray:
    """Per pixel, the hypothesis depth with most inliers (ties: highest inlier confidence). [P], nan if none."""
    M = len(pixel)
    counts = np.bincount(pixel, minlength=P)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    cos_thr = np.cos(np.radians(conf["inlier_threshold_deg"]))
    score = np.zeros(M)
    pairs_per_obs = counts[pixel]
    # Chunks of whole observations (a hypothesis' pairs stay in one chunk), at most max_pairs pairs each.
    cum = np.cumsum(pairs_per_obs)
    lo = 0
    while lo < M:
        hi = int(np.searchsorted(cum, (cum[lo - 1] if lo else 0) + conf["max_pairs"], side="right"))
        hi = max(hi, lo + 1)
        h = np.repeat(np.arange(lo, hi), pairs_per_obs[lo:hi])
        block = np.repeat(np.cumsum(pairs_per_obs[lo:hi]) - pairs_per_obs[lo:hi], pairs_per_obs[lo:hi])
        k = starts[pixel[h]] + (np.arange(len(h)) - block)
        inl = _angles_ok(d[h][:, None] * a[k] + b[k], u[k], cos_thr)
        # Inlier count dominates; the summed confidence (< count) only breaks ties.
        score[lo:hi] = np.bincount(h[inl] - lo, weights=1.0 + 0.5 * w[k[inl]] / np.maximum(counts[pixel[h[inl]]], 1),
                                   minlength=hi - lo)
        lo = hi
    # Argmax per pixel segment: sort by (pixel, -score) and take each segment's first entry.
    best = np.lexsort((-score, pixel))
    first = best[np.r_[0, np.nonzero(np.diff(pixel[best]))[0] + 1]]
    out = np.full(P, np.nan)
    out[pixel[first]] = d[first]
    return out


def _refine(pixel, a, b, u, w, depth0: np.ndarray, conf: dict) -> np.ndarray:
    """Gauss-Newton on each pixel's depth over the inliers of its chosen hypothesis."""
    depth = depth0.copy()
    cos_thr = np.cos(np.radians(conf["inlier_threshold_deg"]))
    inl = _angles_ok(depth[pixel][:, None] * a + b, u, cos_thr)
    pixel, a, b, u, w = pixel[inl], a[inl], b[inl], u[inl], np.maximum(w[inl], 1e-6)
    if len(pixel) == 0:
        return depth
    e1, e2 = _tangent_basis(u)
    ua = np.einsum("mi,mi->m", u, a)
    e1a, e2a = np.einsum("mi,mi->m", e1, a), np.einsum("mi,mi->m", e2, a)
    ub, e1b, e2b = np.einsum("mi,mi->m", u, b), np.einsum("mi,mi->m", e1, b), np.einsum("mi,mi->m", e2, b)
    P = len(depth)
    for _ in range(int(conf["refine_iterations"])):
        dm = depth[pixel]
        uv = dm * ua + ub
        r1, r2 = (dm * e1a + e1b) / uv, (dm * e2a + e2b) / uv
        j1, j2 = (e1a * uv - (dm * e1a + e1b) * ua) / uv**2, (e2a * uv - (dm * e2a + e2b) * ua) / uv**2
        H = np.bincount(pixel, weights=w * (j1 * j1 + j2 * j2), minlength=P)
        g = np.bincount(pixel, weights=w * (j1 * r1 + j2 * r2), minlength=P)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(H > 0, -g / H, 0.0)
        # Damped: the depth may at most halve or double per step (far points have flat costs).
        new = np.clip(depth + np.nan_to_num(step), 0.5 * depth, 2.0 * depth)
        depth = np.where(np.isfinite(depth), new, depth)
    return depth
