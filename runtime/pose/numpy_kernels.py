"""The numpy compute kernels of the robust loop: hypothesis scoring, residuals, normal equations and P3P.

Every backend implements these functions with the same meaning (`kernels.Kernels`).
"""

from __future__ import annotations

import numpy as np
from imloc.runtime.pose.data import Correspondences
from imloc.runtime.pose.kernels import Kernels
from imloc.runtime.pose.p3p import p3p as p3p_solver

# Hypothesis chunk so that one [3 * chunk, n] block stays in cache (RESULTS "Figures from comments").
_BLOCK_ELEMENTS = 250_000


def score_hypotheses(
    R: np.ndarray, t: np.ndarray, data: Correspondences, rows: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Confidence-weighted MSAC scores of M rig poses on `data` (or on its sorted `rows` only).

    R [M, 3, 3], t [M, 3] -> score [M] = sum_i w_i min(r_i^2, thr2_i) (points behind the camera count
    thr2_i), inlier counts [M] int (unweighted).
    """
    if rows is not None:
        data = data.subset(rows)
    M = len(R)
    score = np.zeros(M)
    count = np.zeros(M, dtype=np.int64)
    for k, sl in enumerate(data.cam_slices):
        n = sl.stop - sl.start
        if n == 0:
            continue
        Rk, tk = (R, t) if data.single_camera else data.camera_poses(R, t, k)
        D = _design(data, sl)
        thr2, w = data.thr2[sl], data.w[sl]
        Q = _fused_rows(Rk, tk).transpose(1, 0, 2)  # [3, M, 12]: all a-rows, then b-rows, then z-rows
        thr2_b = np.broadcast_to(thr2, (min(M, max(1, _BLOCK_ELEMENTS // (3 * n))), n))
        chunk = thr2_b.shape[0]
        for s in range(0, M, chunk):
            m = min(chunk, M - s)
            # One product gives a = X - u Z, b = Y - v Z and Z per (hypothesis, point); r^2 = (a^2 + b^2) / Z^2.
            Y = (np.ascontiguousarray(Q[:, s : s + m]).reshape(-1, 12) @ D).reshape(3, m, n)
            a, b, z = Y[0], Y[1], Y[2]
            front = z > 0
            np.multiply(a, a, out=a)
            np.multiply(b, b, out=b)
            a += b
            np.multiply(z, z, out=b)
            with np.errstate(divide="ignore", invalid="ignore"):
                a /= b
            inl = a < thr2
            inl &= front
            np.copyto(a, thr2_b[:m], where=~inl)
            score[s : s + m] += a @ w
            count[s : s + m] += np.count_nonzero(inl, axis=1)
    return score, count


def _design(data: Correspondences, sl: slice) -> np.ndarray:
    """[12, n] rows X~, u X~, v X~ (X~ homogeneous world point, (u, v) its image point), cached per data."""
    cache = data.cache.setdefault("numpy_design", {})
    key = (sl.start, sl.stop)
    if key not in cache:
        n = sl.stop - sl.start
        Xh = np.empty((4, n))
        Xh[:3] = data.X[sl].T
        Xh[3] = 1.0
        cache[key] = np.concatenate([Xh, data.x[sl, 0] * Xh, data.x[sl, 1] * Xh])
    return cache[key]


def _fused_rows(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[M, 3, 12] rows so that rows @ design = (X - u Z, Y - v Z, Z) in camera coordinates."""
    P = np.concatenate([R, t[:, :, None]], axis=2)  # [M, 3, 4]
    Q = np.zeros((len(R), 3, 12))
    Q[:, 0, 0:4] = P[:, 0]
    Q[:, 0, 4:8] = -P[:, 2]
    Q[:, 1, 0:4] = P[:, 1]
    Q[:, 1, 8:12] = -P[:, 2]
    Q[:, 2, 0:4] = P[:, 2]
    return Q


def squared_residuals(R: np.ndarray, t: np.ndarray, data: Correspondences) -> np.ndarray:
    """r^2 [N] of one rig pose (R [3, 3], t [3]); +inf for points on or behind the camera plane."""
    r2 = np.empty(len(data))
    for k, sl in enumerate(data.cam_slices):
        Rk, tk = (R, t) if data.single_camera else data.camera_poses(R[None], t[None], k)
        Rk, tk = np.reshape(Rk, (3, 3)), np.reshape(tk, (3,))
        Xc = data.X[sl] @ Rk.T + tk
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            d = Xc[:, :2] / z[:, None] - data.x[sl]
        r2[sl] = np.where(z > 0, np.einsum("ij,ij->i", d, d), np.inf)
    return r2


def normal_equations(
    R: np.ndarray, t: np.ndarray, data: Correspondences, loss: str, scale2: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """Robust cost and Gauss-Newton system of a rig pose for the left update
    R <- exp([w]x) R, t <- exp([w]x) t + d (params [w, d]).

    loss: "truncated" (cost min(r^2, s^2), IRLS weight 1 inside) or "cauchy" (cost s^2 log(1 + r^2/s^2)),
    scale2 [N] = s^2 per point, weighted by confidence. Returns (cost, H [6, 6] = J^T W J, g [6] = J^T W r).
    """
    cost = 0.0
    H = np.zeros((6, 6))
    g = np.zeros(6)
    Xr = data.X @ R.T + t
    for k, sl in enumerate(data.cam_slices):
        n = sl.stop - sl.start
        if n == 0:
            continue
        Xk = Xr[sl] if data.single_camera else Xr[sl] @ data.cam_R[k].T + data.cam_t[k]
        z = Xk[:, 2]
        front = z > 1e-12
        iz = np.where(front, 1.0 / np.where(front, z, 1.0), 0.0)
        px, py = Xk[:, 0] * iz, Xk[:, 1] * iz
        rx, ry = px - data.x[sl, 0], py - data.x[sl, 1]
        r2 = rx * rx + ry * ry
        s2, w = scale2[sl], data.w[sl]
        if loss == "truncated":
            inside = front & (r2 < s2)
            cost += float(w @ np.where(inside, r2, s2))
            wt = np.where(inside, w, 0.0)
        else:
            cost += float(w @ np.where(front, s2 * np.log1p(r2 / s2), 0.0))
            wt = np.where(front, w / (1.0 + r2 / s2), 0.0)
        # J = [Jx | Jy] per point: the two rows of d(projection)/d(params), side by side.
        J = np.empty((n, 12))
        if data.single_camera:
            # Closed-form rows for the camera frame itself (the common case, and the fast one).
            pxy = px * py
            J[:, 0], J[:, 1], J[:, 2] = -pxy, 1.0 + px * px, -py
            J[:, 3], J[:, 4], J[:, 5] = iz, 0.0, -px * iz
            J[:, 6], J[:, 7], J[:, 8] = -(1.0 + py * py), pxy, px
            J[:, 9], J[:, 10], J[:, 11] = 0.0, iz, -py * iz
        else:
            # Rows of d(projection)/d(camera point), rotated back into the rig frame.
            A = np.zeros((n, 2, 3))
            A[:, 0, 0] = iz
            A[:, 0, 2] = -px * iz
            A[:, 1, 1] = iz
            A[:, 1, 2] = -py * iz
            A = A @ data.cam_R[k]
            Xk_r = Xr[sl]
            J[:, 0:3], J[:, 3:6] = np.cross(Xk_r, A[:, 0]), A[:, 0]
            J[:, 6:9], J[:, 9:12] = np.cross(Xk_r, A[:, 1]), A[:, 1]
        Jw = J * wt[:, None]
        HH = Jw.T @ J
        H += HH[:6, :6] + HH[6:, 6:]
        g += Jw[:, :6].T @ rx + Jw[:, 6:].T @ ry
    return cost, H, g


def p3p(samples: np.ndarray, data: Correspondences) -> tuple[np.ndarray, np.ndarray]:
    """Every valid P3P (Lambda Twist) solution of minimal samples [B, 3]: R [M, 3, 3], t [M, 3]."""
    bearings = data.cache.get("numpy_bearings")
    if bearings is None:  # cached per data: the loop solves many batches on the same points
        bearings = data.cache["numpy_bearings"] = np.concatenate([data.x, np.ones((len(data), 1))], axis=1)
    R, t, valid = p3p_solver(bearings[samples], data.X[samples])
    return R[valid], t[valid]


KERNELS = Kernels("numpy", score_hypotheses, squared_residuals, normal_equations, p3p)
