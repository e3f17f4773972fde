"""The interface between the robust loop and a compute backend: what the loop and the estimators call, whichever
backend (numpy, OpenCL) computes it. The loop, the estimators and the refinement never ask which backend runs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Kernels:
    """A backend's functions, all on `Correspondences` (`data`) in focal-normalised units:

    - score_hypotheses(R [M,3,3], t [M,3], data, rows=None) -> (MSAC score [M], inlier count [M])
    - squared_residuals(R [3,3], t [3], data) -> r2 [N] (+inf behind the camera)
    - normal_equations(R, t, data, loss, scale2 [N]) -> (cost, H [6,6], g [6])
    - p3p(samples [B,3], data) -> (R [M,3,3], t [M,3]) of the valid P3P solutions, in the order of p3p.py
      (sample-major, 4 slots each)
    """

    name: str
    score_hypotheses: Callable
    squared_residuals: Callable
    normal_equations: Callable
    p3p: Callable
