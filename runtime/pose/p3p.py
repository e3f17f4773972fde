"""P3P minimal solver (Lambda Twist, Persson and Nordberg, ECCV 2018), vectorised over a batch of samples.

Solves `lambda_i * x_i = R @ X_i + t` for three bearing vectors `x_i` and world points `X_i`; up to four
poses per sample. Follows the structure of PoseLib's `p3p_lambdatwist` (cubic for the degenerate conic,
eigen decomposition with one known zero eigenvalue, a few Newton steps on the depths), written for numpy
arrays of samples instead of one sample at a time.
"""

from __future__ import annotations

import numpy as np

MAX_SOLUTIONS = 4
_DOUBLE_ROOT_TOL = 1e-12


def no_solutions(batch: int, max_solutions: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A batched solver's output before it solves: R [B, S, 3, 3] and t [B, S, 3] all NaN, valid [B, S] all False."""
    return (np.full((batch, max_solutions, 3, 3), np.nan), np.full((batch, max_solutions, 3), np.nan),
            np.zeros((batch, max_solutions), dtype=bool))


def p3p(x: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched P3P.

    x: [B, 3, 3] bearing vectors (rows, any positive scale), X: [B, 3, 3] world points (rows).
    Returns R [B, 4, 3, 3], t [B, 4, 3] (world-to-camera) and valid [B, 4] bool; invalid slots hold NaN.
    """
    x = np.asarray(x, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    B = x.shape[0]
    R_out, t_out, valid = no_solutions(B, MAX_SOLUTIONS)
    if B == 0:
        return R_out, t_out, valid

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        dX12, dX13, dX23 = X[:, 0] - X[:, 1], X[:, 0] - X[:, 2], X[:, 1] - X[:, 2]
        a12, a13, a23 = (np.einsum("bi,bi->b", d, d) for d in (dX12, dX13, dX23))
        b12 = np.einsum("bi,bi->b", x[:, 0], x[:, 1])
        b13 = np.einsum("bi,bi->b", x[:, 0], x[:, 2])
        b23 = np.einsum("bi,bi->b", x[:, 1], x[:, 2])

        D1 = np.zeros((B, 3, 3))
        D1[:, 0, 0] = a23
        D1[:, 0, 1] = D1[:, 1, 0] = -a23 * b12
        D1[:, 1, 1] = a23 - a12
        D1[:, 1, 2] = D1[:, 2, 1] = a12 * b23
        D1[:, 2, 2] = -a12
        D2 = np.zeros((B, 3, 3))
        D2[:, 0, 0] = a23
        D2[:, 0, 2] = D2[:, 2, 0] = -a23 * b13
        D2[:, 1, 1] = -a13
        D2[:, 1, 2] = D2[:, 2, 1] = a13 * b23
        D2[:, 2, 2] = a23 - a13
        DX1, DX2 = _adjugate_columns(D1), _adjugate_columns(D2)

        # det(D1 + gamma * D2) = c3 gamma^3 + c2 gamma^2 + c1 gamma + c0; one real root is enough.
        c3 = np.einsum("bi,bi->b", D2[:, :, 0], DX2[:, :, 0])
        c2 = np.einsum("bij,bij->b", D1, DX2) / c3
        c1 = np.einsum("bij,bij->b", D2, DX1) / c3
        c0 = np.einsum("bi,bi->b", D1[:, :, 0], DX1[:, :, 0]) / c3
        gamma = _one_cubic_root(c2, c1, c0)

        D0 = D1 + gamma[:, None, None] * D2
        E0, E1, sig1, sig2 = _eig3x3_known_zero(D0)
        s = np.sqrt(-sig2 / sig1)

        # Inverse of [dX12, dX13, dX12 x dX13] (columns) from cross products; collinear or coincident
        # world points make it singular and those samples get no solution.
        A0, A1 = dX12, dX13
        A2 = _cross(A0, A1)
        det = np.einsum("bi,bi->b", A2, A2)
        scale = np.maximum(a12, a13)
        solvable = np.isfinite(det) & (det > 1e-12 * scale * scale)
        XX = np.stack([_cross(A1, A2), _cross(A2, A0), A2], axis=1) / np.where(solvable, det, np.nan)[:, None, None]

        lams, oks = [], []
        for sign in (1.0, -1.0):
            u = E0 - (sign * s)[:, None] * E1  # [B, 3]: u . lambda = 0
            for lam, ok in _depths_from_line(u, a12, a13, a23, b12, b13, b23):
                lams.append(lam)
                oks.append(ok & solvable)
        valid = np.stack(oks, axis=1)  # [B, 4]
        b_idx, slot = np.nonzero(valid)
        lam = np.stack(lams, axis=1)[b_idx, slot]  # only the candidates that exist
        lam = _refine_depths(lam, a12[b_idx], a13[b_idx], a23[b_idx], b12[b_idx], b13[b_idx], b23[b_idx])
        xb, Xb = x[b_idx], X[b_idx]
        v1 = lam[:, 0:1] * xb[:, 0] - lam[:, 1:2] * xb[:, 1]
        v2 = lam[:, 0:1] * xb[:, 0] - lam[:, 2:3] * xb[:, 2]
        R = _stack_columns(v1, v2, _cross(v1, v2)) @ XX[b_idx]
        t = lam[:, 0:1] * xb[:, 0] - np.einsum("bij,bj->bi", R, Xb[:, 0])
        good = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
        valid[b_idx[~good], slot[~good]] = False
        R_out[b_idx[good], slot[good]] = R[good]
        t_out[b_idx[good], slot[good]] = t[good]
    return R_out, t_out, valid


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (np.cross costs more in axis handling than in arithmetic here)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _stack_columns(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.stack([a, b, c], axis=-1)


def _adjugate_columns(D: np.ndarray) -> np.ndarray:
    """Columns c1 x c2, c2 x c0, c0 x c1 of a batch of 3x3 matrices (as columns)."""
    c0, c1, c2 = D[:, :, 0], D[:, :, 1], D[:, :, 2]
    return _stack_columns(_cross(c1, c2), _cross(c2, c0), _cross(c0, c1))


def _one_cubic_root(c2: np.ndarray, c1: np.ndarray, c0: np.ndarray) -> np.ndarray:
    """A real root of g^3 + c2 g^2 + c1 g + c0 (Cardano or trigonometric form), plus one Newton step."""
    a = c1 - c2 * c2 / 3.0
    b = (2.0 * c2**3 - 9.0 * c2 * c1) / 27.0 + c0
    disc = b * b / 4.0 + a**3 / 27.0
    sq = np.sqrt(np.maximum(disc, 0.0))
    root_cardano = np.cbrt(-0.5 * b + sq) + np.cbrt(-0.5 * b - sq) - c2 / 3.0
    arg = np.clip(3.0 * b / (2.0 * a) * np.sqrt(-3.0 / np.minimum(a, -1e-300)), -1.0, 1.0)
    root_trig = 2.0 * np.sqrt(np.maximum(-a / 3.0, 0.0)) * np.cos(np.arccos(arg) / 3.0) - c2 / 3.0
    g = np.where(disc > 0, root_cardano, root_trig)
    f = ((g + c2) * g + c1) * g + c0
    df = (3.0 * g + 2.0 * c2) * g + c1
    step = f / df
    return np.where(np.isfinite(step), g - step, g)


def _eig3x3_known_zero(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvectors of the two non-zero eigenvalues of symmetric 3x3 matrices with one zero eigenvalue."""
    m00, m01, m02 = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    m11, m12, m22 = M[:, 1, 1], M[:, 1, 2], M[:, 2, 2]
    p1 = -m00 - m11 - m22
    p0 = -m01 * m01 - m02 * m02 - m12 * m12 + m00 * (m11 + m22) + m11 * m22
    disc = np.sqrt(p1 * p1 / 4.0 - p0)
    sa, sb = -p1 / 2.0 + disc, -p1 / 2.0 - disc
    swap = np.abs(sa) < np.abs(sb)
    sig1, sig2 = np.where(swap, sb, sa), np.where(swap, sa, sb)

    def vec(sig: np.ndarray) -> np.ndarray:
        c = sig * sig + m00 * m11 - sig * (m00 + m11) - m01 * m01
        a1 = (sig * m02 + m01 * m12 - m02 * m11) / c
        a2 = (sig * m12 + m01 * m02 - m00 * m12) / c
        n = 1.0 / np.sqrt(1.0 + a1 * a1 + a2 * a2)
        return np.stack([a1 * n, a2 * n, n], axis=-1)

    return vec(sig1), vec(sig2), sig1, sig2


def _depths_from_line(u, a12, a13, a23, b12, b13, b23):
    """Intersect the line u . lambda = 0 with the distance constraints: two candidate depth triples.

    Yields (lambda [B, 3], ok [B]) twice (the two roots tau of a quadratic), choosing per sample which
    depth to eliminate so as not to divide by a small u component (as PoseLib does).
    """
    u1, u2, u3 = u[:, 0], u[:, 1], u[:, 2]
    switch = np.abs(u1) < np.abs(u2)
    # Branch A (switch): lambda2 = w0 lambda1 + w1 lambda3.  Branch B: lambda1 = w0 lambda2 + w1 lambda3.
    w0 = np.where(switch, -u1 / u2, -u2 / u1)
    w1 = np.where(switch, -u3 / u2, -u3 / u1)
    a = np.where(
        switch,
        -a13 * w1 * w1 + 2 * a13 * b23 * w1 - a13 + a23,
        (a13 - a12) * w1 * w1 + 2.0 * a12 * b13 * w1 - a12,
    )
    b = np.where(
        switch,
        2 * a13 * b23 * w0 - 2 * a23 * b13 - 2 * a13 * w0 * w1,
        -2.0 * a13 * b12 * w1 + 2.0 * a12 * b13 * w0 - 2.0 * w0 * w1 * (a12 - a13),
    )
    c = np.where(switch, -a13 * w0 * w0 + a23, (a13 - a12) * w0 * w0 - 2.0 * a13 * b12 * w0 + a13)
    b2m4ac = b * b - 4.0 * a * c
    real = b2m4ac >= -_DOUBLE_ROOT_TOL
    sq = np.sqrt(np.maximum(b2m4ac, 0.0))
    tau1 = np.where(b > 0, 2.0 * c / (-b - sq), 2.0 * c / (-b + sq))
    tau2 = c / (a * tau1)
    for k, tau in enumerate((tau1, tau2)):
        ok = real & (tau > 0)
        if k == 1:
            ok &= b2m4ac >= _DOUBLE_ROOT_TOL  # a double root gives one solution, not two
        # Depth of the point not on the line's free pair, from one distance constraint.
        first = np.where(
            switch, np.sqrt(a13 / (tau * (tau - 2.0 * b13) + 1.0)), np.sqrt(a23 / (tau * (tau - 2.0 * b23) + 1.0))
        )
        third = tau * first
        other = w0 * first + w1 * third
        lam = np.where(
            switch[:, None], np.stack([first, other, third], -1), np.stack([other, first, third], -1)
        )
        ok &= (other > 0) & np.isfinite(lam).all(axis=1)
        yield lam, ok


def _refine_depths(lam, a12, a13, a23, b12, b13, b23, iterations: int = 3):
    """Newton steps on the three distance equations (closed-form inverse Jacobian)."""
    l1, l2, l3 = lam[:, 0].copy(), lam[:, 1].copy(), lam[:, 2].copy()
    for _ in range(iterations):
        r1 = l1 * l1 - 2.0 * l1 * l2 * b12 + l2 * l2 - a12
        r2 = l1 * l1 - 2.0 * l1 * l3 * b13 + l3 * l3 - a13
        r3 = l2 * l2 - 2.0 * l2 * l3 * b23 + l3 * l3 - a23
        x11, x12 = l1 - l2 * b12, l2 - l1 * b12
        x21, x23 = l1 - l3 * b13, l3 - l1 * b13
        x32, x33 = l2 - l3 * b23, l3 - l2 * b23
        det = 0.5 / (x11 * x23 * x32 + x12 * x21 * x33)
        d1 = (-x23 * x32 * r1 - x12 * x33 * r2 + x12 * x23 * r3) * det
        d2 = (-x21 * x33 * r1 + x11 * x33 * r2 - x11 * x23 * r3) * det
        d3 = (x21 * x32 * r1 - x11 * x32 * r2 - x12 * x21 * r3) * det
        step_ok = np.isfinite(d1) & np.isfinite(d2) & np.isfinite(d3)
        l1 = np.where(step_ok, l1 + d1, l1)
        l2 = np.where(step_ok, l2 + d2, l2)
        l3 = np.where(step_ok, l3 + d3, l3)
    return np.stack([l1, l2, l3], -1)
