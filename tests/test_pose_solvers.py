"""Minimal solvers: batched Lambda Twist P3P and resultant gP3P against exact synthetic poses,
against each other and against PoseLib's solvers; near-degenerate configurations."""

import numpy as np
import pytest
from imloc.runtime.pose.gp3p import gp3p
from imloc.runtime.pose.p3p import p3p
from imloc.tools.pose_problems import random_rotation


def _exact_problems(rng, B, rig=False):
    R = np.stack([random_rotation(rng) for _ in range(B)])
    t = rng.normal(0, 1, (B, 3))
    origins = rng.normal(0, 0.5, (B, 3, 3)) if rig else np.zeros((B, 3, 3))
    dirs = rng.normal(0, 1, (B, 3, 3)) + np.array([0.0, 0.0, 2.5])
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    P = origins + rng.uniform(1, 6, (B, 3, 1)) * dirs  # points in the camera / rig frame
    X = np.einsum("bji,bkj->bki", R, P - t[:, None])  # world points: R^T (P - t)
    return R, t, origins, dirs, X


def _pose_err(Rs, ts, R, t):
    return np.abs(Rs - R[:, None]).max(axis=(-1, -2)) + np.abs(ts - t[:, None]).max(axis=-1)


def _reprojection_ok(Rs, ts, valid, rays_o, rays_d, X):
    """Every returned pose puts each world point on its ray (in front): a real solution, not a guess."""
    for b, k in zip(*np.nonzero(valid)):
        P = X[b] @ Rs[b, k].T + ts[b, k] - rays_o[b]
        cos = np.einsum("ij,ij->i", P, rays_d[b]) / np.linalg.norm(P, axis=1) / np.linalg.norm(rays_d[b], axis=1)
        assert np.all(cos > 1 - 1e-9), (b, k, cos)
        assert np.allclose(Rs[b, k] @ Rs[b, k].T, np.eye(3), atol=1e-9)


def test_p3p_recovers_exact_poses():
    rng = np.random.default_rng(0)
    R, t, o, d, X = _exact_problems(rng, 500)
    Rs, ts, valid = p3p(d, X)
    err = np.where(valid, _pose_err(Rs, ts, R, t), np.inf).min(axis=1)
    assert np.all(err < 1e-8), np.max(err)
    assert np.all(np.isnan(Rs[~valid]))
    _reprojection_ok(Rs, ts, valid, o, d, X)


def test_p3p_finds_all_solutions_like_gp3p_and_poselib():
    """Solution sets agree with an independent solver (octic via gP3P with one centre) and PoseLib."""
    poselib = pytest.importorskip("poselib")
    rng = np.random.default_rng(1)
    R, t, o, d, X = _exact_problems(rng, 300)
    Rs, ts, valid = p3p(d, X)
    Rg, tg, vg = gp3p(o, d, X)
    four = 0
    for b in range(len(X)):
        ours = [np.concatenate([Rs[b, k].ravel(), ts[b, k]]) for k in np.flatnonzero(valid[b])]
        octic = [np.concatenate([Rg[b, k].ravel(), tg[b, k]]) for k in np.flatnonzero(vg[b])]
        ref = [np.concatenate([p.R.ravel(), p.t]) for p in poselib.p3p(d[b], X[b])]
        four += len(ours) == 4
        assert len(ours) == len(ref) == len(octic), (b, len(ours), len(ref), len(octic))
        for other in (octic, ref):
            for s in ours:
                assert min(np.abs(s - q).max() for q in other) < 1e-6
    assert four > 0  # the set includes problems with four real solutions


def test_gp3p_recovers_exact_rig_poses():
    poselib = pytest.importorskip("poselib")
    rng = np.random.default_rng(2)
    R, t, o, d, X = _exact_problems(rng, 300, rig=True)
    Rs, ts, valid = gp3p(o, d, X)
    err = np.where(valid, _pose_err(Rs, ts, R, t), np.inf).min(axis=1)
    assert np.all(err < 1e-7), np.max(err)
    _reprojection_ok(Rs, ts, valid, o, d, X)
    # Same solution count as PoseLib's gP3P on every sample with positive depths.
    for b in range(60):
        ref = poselib.gp3p(o[b], d[b], X[b])
        ref = [p for p in ref if np.all(np.einsum("ij,ij->i", X[b] @ p.R.T + p.t - o[b], d[b]) > 0)]
        assert valid[b].sum() == len(ref)


@pytest.mark.parametrize("solver", ["p3p", "gp3p"])
def test_solvers_near_degenerate_configurations(solver):
    """Collinear / coincident points and parallel rays give no solution or finite ones, never NaN poses
    marked valid; nearly collinear (but solvable) points still recover the pose."""
    rng = np.random.default_rng(3)
    R, t, o, d, X = _exact_problems(rng, 200)
    solve = (lambda d, X: p3p(d, X)) if solver == "p3p" else (lambda d, X: gp3p(np.zeros_like(d), d, X))
    # Exactly collinear world points.
    Xc = X.copy()
    Xc[:, 2] = 0.3 * Xc[:, 0] + 0.7 * Xc[:, 1]
    # Two coincident world points, and identical bearings.
    Xs = X.copy()
    Xs[:, 1] = Xs[:, 0]
    ds = d.copy()
    ds[:, 1] = ds[:, 0]
    for dd, XX in ((d, Xc), (d, Xs), (ds, X)):
        Rs, ts, valid = solve(dd, XX)
        assert np.isfinite(Rs[valid]).all() and np.isfinite(ts[valid]).all()
    # Nearly collinear: the third point 1 mm off the line through the first two (1-6 m away).
    Xn = X.copy()
    u = Xn[:, 1] - Xn[:, 0]
    perp = np.cross(u, rng.normal(size=(200, 3)))
    perp /= np.linalg.norm(perp, axis=1, keepdims=True)
    Xn[:, 2] = Xn[:, 0] + 0.5 * u + 1e-3 * perp
    P = np.einsum("bij,bkj->bki", R, Xn) + t[:, None]
    dn = P / np.linalg.norm(P, axis=-1, keepdims=True)
    front = (P[..., 2] > 0.1).all(axis=1)
    Rs, ts, valid = solve(dn[front], Xn[front])
    err = np.where(valid, _pose_err(Rs, ts, R[front], t[front]), np.inf).min(axis=1)
    assert np.median(err) < 1e-5 and np.mean(err < 1e-3) > 0.9


def test_solvers_empty_batch():
    assert p3p(np.zeros((0, 3, 3)), np.zeros((0, 3, 3)))[2].shape == (0, 4)
    assert gp3p(np.zeros((0, 3, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3, 3)))[2].shape == (0, 8)
