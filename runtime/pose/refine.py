"""Non-linear pose refinement: Levenberg-Marquardt on SE(3) of a robust, confidence-weighted
reprojection cost in focal-normalised coordinates (the local optimisation and the final polish)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from imloc.runtime.pose.data import Correspondences

NormalEquations = Callable[[np.ndarray, np.ndarray, Correspondences, str, np.ndarray], tuple]


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the axis-angle vector w (Rodrigues)."""
    theta = float(np.linalg.norm(w))
    Wx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + Wx
    return np.eye(3) + np.sin(theta) / theta * Wx + (1.0 - np.cos(theta)) / theta**2 * (Wx @ Wx)


def refine_pose(
    R: np.ndarray,
    t: np.ndarray,
    data: Correspondences,
    normal_equations: NormalEquations,
    loss: str,
    scale2: np.ndarray,
    max_iterations: int,
) -> tuple[np.ndarray, np.ndarray, float]:
    """LM refinement. Returns (R, t, cost). A step is kept only if it lowers the cost."""
    cost, H, g = normal_equations(R, t, data, loss, scale2)
    lam = 1e-3
    for _ in range(max_iterations):
        if not np.isfinite(cost) or np.max(np.abs(g)) < 1e-16:
            break
        improved = converged = False
        for _retry in range(8):
            try:
                step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), -g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            if np.linalg.norm(step) < 1e-9 * (1.0 + np.linalg.norm(t)):
                converged = True  # the step no longer moves the pose: stop instead of raising lambda
                break
            dR = so3_exp(step[:3])
            R_new, t_new = dR @ R, dR @ t + step[3:]
            new_cost, H_new, g_new = normal_equations(R_new, t_new, data, loss, scale2)
            if new_cost < cost:
                converged = cost - new_cost < 1e-9 * cost
                R, t, cost, H, g = R_new, t_new, new_cost, H_new, g_new
                lam = max(lam * 0.1, 1e-10)
                improved = True
                break
            lam *= 10.0
        if not improved or converged:
            break
    return R, t, cost
