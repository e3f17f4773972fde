"""Generalized P3P (camera rigs): three rays (origin, direction) in the rig frame and three world points,
vectorised over a batch of samples.

Unknowns are the depths along the rays; the three pairwise-distance constraints
|c_i + l_i d_i - c_j - l_j d_j|^2 = |X_i - X_j|^2 are quadrics. Eliminating l2 (resultant of the two
constraints that contain it) and then l3 (resultant with the third, reduced modulo it) leaves one
polynomial of degree 8 in l1 (Bezout bound 4 x 2), whose real roots come from a batched companion
matrix. l3 and l2 follow linearly, a few Newton steps polish the depths and the pose is the rigid motion
between the three world points and the three points on the rays.
"""

from __future__ import annotations

import numpy as np
from imloc.runtime.pose.p3p import no_solutions

MAX_SOLUTIONS = 8
_DEG = 8


def gp3p(origins: np.ndarray, directions: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched gP3P.

    origins [B, 3, 3] ray origins (camera centres in the rig frame), directions [B, 3, 3], X [B, 3, 3].
    Returns R [B, 8, 3, 3], t [B, 8, 3] world-to-rig (X_rig = R X + t) and valid [B, 8].
    """
    c = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    B = len(X)
    R_out, t_out, valid = no_solutions(B, MAX_SOLUTIONS)
    if B == 0:
        return R_out, t_out, valid
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        # Condition: centre both point sets and bring them to unit size.
        Xm, cm = X.mean(axis=1, keepdims=True), c.mean(axis=1, keepdims=True)
        scale = np.linalg.norm(X - Xm, axis=-1).mean(axis=1)[:, None, None]
        Xn, cn = (X - Xm) / scale, (c - cm) / scale

        poly, parts = _octic(cn, d, Xn)
        roots = _real_roots(poly)  # [B, 8], NaN where complex
        # Only real roots go on: [K, 1] candidates with their sample index.
        b_idx, slot = np.nonzero(np.isfinite(roots))
        l1 = roots[b_idx, slot][:, None]
        U, V, B1, B2s, C1, C2s = (p[b_idx] for p in parts)
        cK, dK, XK = cn[b_idx], d[b_idx], Xn[b_idx]
        l3 = -_polyval(V, l1) / _polyval(U, l1)
        u = _polyval(B2s, l3) - _polyval(B1, l1)
        v = _polyval(C2s, l3) - _polyval(C1, l1)
        lam = np.stack([l1, -v / u, l3], axis=-1)  # [K, 1, 3]
        lam = _newton(lam, cK, dK, XK)

        P = cK[:, None] + lam[..., None] * dK[:, None]  # [K, 1, 3, 3] points on the rays
        R, t = _rigid_from_points(np.broadcast_to(XK[:, None], P.shape), P)
        resid = _constraint_residuals(lam, cK, dK, XK)
        ok = (
            np.isfinite(lam).all(-1)
            & (lam > 0).all(-1)
            & (resid < 1e-6)
            & np.isfinite(R).all((-1, -2))
            & np.isfinite(t).all(-1)
        )[:, 0]
        R, t = R[:, 0], t[:, 0]
        # Undo the conditioning: X_rig = R (X - Xm) + s t' + cm.
        t = scale[b_idx, 0] * t + cm[b_idx, 0] - np.einsum("kij,kj->ki", R, Xm[b_idx, 0])
        R_out[b_idx[ok], slot[ok]] = R[ok]
        t_out[b_idx[ok], slot[ok]] = t[ok]
        valid[b_idx[ok], slot[ok]] = True
    return R_out, t_out, valid


def _pmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of batched univariate polynomials a [B, m], b [B, n] (coefficient k = power k)."""
    out = np.zeros((a.shape[0], a.shape[1] + b.shape[1] - 1))
    for i in range(a.shape[1]):
        out[:, i : i + b.shape[1]] += a[:, i : i + 1] * b
    return out


def _padd(*ps: np.ndarray) -> np.ndarray:
    n = max(p.shape[1] for p in ps)
    out = np.zeros((ps[0].shape[0], n))
    for p in ps:
        out[:, : p.shape[1]] += p
    return out


def _bmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of batched bivariate polynomials [B, i, j] (coefficient of l1^i l3^j)."""
    out = np.zeros((a.shape[0], a.shape[1] + b.shape[1] - 1, a.shape[2] + b.shape[2] - 1))
    for i in range(a.shape[1]):
        for j in range(a.shape[2]):
            out[:, i : i + b.shape[1], j : j + b.shape[2]] += a[:, i : i + 1, j : j + 1] * b
    return out


def _bpad(p: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((p.shape[0], n, n))
    out[:, : p.shape[1], : p.shape[2]] = p
    return out


def _octic(c, d, X):
    dot = lambda a, b: np.einsum("bi,bi->b", a, b)  # noqa: E731
    e12, e13, e23 = c[:, 0] - c[:, 1], c[:, 0] - c[:, 2], c[:, 1] - c[:, 2]
    b12, b13, b23 = dot(d[:, 0], d[:, 1]), dot(d[:, 0], d[:, 2]), dot(d[:, 1], d[:, 2])
    k12 = dot(e12, e12) - dot(X[:, 0] - X[:, 1], X[:, 0] - X[:, 1])
    k13 = dot(e13, e13) - dot(X[:, 0] - X[:, 2], X[:, 0] - X[:, 2])
    k23 = dot(e23, e23) - dot(X[:, 1] - X[:, 2], X[:, 1] - X[:, 2])
    one = np.ones(len(c))
    # f12 = l2^2 + B1(l1) l2 + C1(l1);  f23 = l2^2 + B2(l3) l2 + C2(l3);  f13 = l3^2 + p(l1) l3 + q(l1).
    B1 = np.stack([-2 * dot(d[:, 1], e12), -2 * b12], -1)
    C1 = np.stack([k12, 2 * dot(d[:, 0], e12), one], -1)
    B2 = np.stack([2 * dot(d[:, 1], e23), -2 * b23], -1)
    C2 = np.stack([k23, -2 * dot(d[:, 2], e23), one], -1)
    p = np.stack([-2 * dot(d[:, 2], e13), -2 * b13], -1)
    q = np.stack([k13, 2 * dot(d[:, 0], e13), one], -1)

    # As bivariate polynomials in (l1, l3): univariate in l1 -> [B, n, 1], in l3 -> [B, 1, n].
    B1b, C1b = B1[:, :, None], C1[:, :, None]
    B2b, C2b = B2[:, None, :], C2[:, None, :]
    u = _bpad(B2b, 3) - _bpad(B1b, 3)
    v = _bpad(C2b, 3) - _bpad(C1b, 3)
    # Res_l2(f12, f23) = u^2 C1 - u v B1 + v^2 with u = B2 - B1, v = C2 - C1.
    g = _bpad(_bmul(_bmul(u, u), C1b), 7) - _bpad(_bmul(_bmul(u, v), B1b), 7) + _bpad(_bmul(v, v), 7)
    # Reduce g modulo f13 in l3: l3^2 = -p l3 - q.
    G = [g[:, :, j] for j in range(g.shape[2])]
    for j in range(len(G) - 1, 1, -1):
        G[j - 1] = _padd(G[j - 1], -_pmul(G[j], p))
        G[j - 2] = _padd(G[j - 2], -_pmul(G[j], q))
    U, V = G[1], G[0]
    # Res_l3(f13, U l3 + V) = U^2 q - U V p + V^2: degree 8 in l1 (higher terms cancel).
    poly = _padd(_pmul(_pmul(U, U), q), -_pmul(_pmul(U, V), p), _pmul(V, V))[:, : _DEG + 1]
    return poly, (U, V, B1, B2b[:, 0, :], C1, C2b[:, 0, :])


def _polyval(p: np.ndarray, x: np.ndarray) -> np.ndarray:
    """p [B, n] at x [B, k]."""
    out = np.zeros_like(x)
    for i in range(p.shape[1] - 1, -1, -1):
        out = out * x + p[:, i : i + 1]
    return out


def _real_roots(poly: np.ndarray) -> np.ndarray:
    """Real roots of batched polynomials [B, 9] via companion matrices; [B, 8] with NaN for complex ones.

    Where the leading coefficient (nearly) vanishes the degree drops; those samples are solved in 1/l1
    (reversed coefficients), so that the finite roots survive and the lost ones go to infinity.
    """
    B, n = poly.shape[0], poly.shape[1] - 1
    scale = np.max(np.abs(poly), axis=1)
    reverse = np.abs(poly[:, -1]) < 1e-10 * scale
    p = np.where(reverse[:, None], poly[:, ::-1], poly)
    lead = p[:, -1]
    ok = np.abs(lead) > 1e-300
    monic = p[:, :-1] / np.where(ok, lead, 1.0)[:, None]
    comp = np.zeros((B, n, n))
    comp[:, 1:, :-1] = np.eye(n - 1)
    comp[:, :, -1] = -monic
    comp[~ok | ~np.isfinite(monic).all(axis=1)] = 0.0
    ev = np.linalg.eigvals(comp)
    real = (np.abs(ev.imag) < 1e-6 * (1.0 + np.abs(ev.real))) & ok[:, None]
    roots = np.where(real, ev.real, np.nan)
    with np.errstate(divide="ignore"):
        return np.where(reverse[:, None], 1.0 / roots, roots)


def _chord(lam, c, d, i: int, j: int) -> np.ndarray:
    """Vector between the points at depths lam[..., i] and lam[..., j] on rays i and j: [B, S, 3]."""
    return c[:, None, i] - c[:, None, j] + lam[..., i : i + 1] * d[:, None, i] - lam[..., j : j + 1] * d[:, None, j]


def _constraint_residuals(lam, c, d, X):
    out = np.zeros(lam.shape[:-1])
    for i, j in ((0, 1), (0, 2), (1, 2)):
        Pij = _chord(lam, c, d, i, j)
        D2 = np.sum((X[:, i] - X[:, j]) ** 2, axis=-1)[:, None]
        out = np.maximum(out, np.abs(np.sum(Pij**2, axis=-1) - D2) / (D2 + 1e-12))
    return out


def _newton(lam, c, d, X, iterations: int = 3):
    pairs = ((0, 1), (0, 2), (1, 2))
    for _ in range(iterations):
        F = np.zeros(lam.shape)
        J = np.zeros(lam.shape + (3,))
        for row, (i, j) in enumerate(pairs):
            Pij = _chord(lam, c, d, i, j)
            F[..., row] = np.sum(Pij**2, -1) - np.sum((X[:, i] - X[:, j]) ** 2, -1)[:, None]
            J[..., row, i] = 2 * np.sum(Pij * d[:, None, i], -1)
            J[..., row, j] = -2 * np.sum(Pij * d[:, None, j], -1)
        good = np.isfinite(J).all((-1, -2)) & (np.abs(np.linalg.det(np.where(np.isfinite(J), J, 0))) > 1e-300)
        Jsafe = np.where(good[..., None, None], J, np.eye(3))
        step = np.linalg.solve(Jsafe, np.where(good[..., None], F, 0.0)[..., None])[..., 0]
        lam = lam - step
    return lam


def _rigid_from_points(A: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t with P = R A + t for batched point triples A, P [..., 3, 3] (Kabsch)."""
    finite = np.isfinite(P).all((-1, -2))
    P = np.where(finite[..., None, None], P, 0.0)
    Am, Pm = A.mean(-2, keepdims=True), P.mean(-2, keepdims=True)
    H = np.swapaxes(A - Am, -1, -2) @ (P - Pm)
    U, _, Vt = np.linalg.svd(H)
    S = np.ones(H.shape[:-1])
    S[..., 2] = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    R = np.swapaxes(Vt, -1, -2) @ (S[..., :, None] * np.swapaxes(U, -1, -2))
    t = Pm[..., 0, :] - np.einsum("...ij,...j->...i", R, Am[..., 0, :])
    R = np.where(finite[..., None, None], R, np.nan)
    return R, t
