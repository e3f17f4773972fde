"""Compute backends of the robust loop. A backend is three functions with the meaning of those in
`numpy_kernels` (score_hypotheses, squared_residuals, normal_equations); the loop itself is shared.
`poselib` is not a backend of this loop but a reference estimator behind the same public interface."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

from imloc.core.errors import InputError
from imloc.runtime.pose import numpy_kernels

BACKENDS = ("numpy", "opencl", "poselib")


@dataclass(frozen=True)
class Kernels:
    """score_hypotheses(R [M,3,3], t [M,3], data, rows=None) -> (score [M], inlier count [M]);
    squared_residuals(R, t, data) -> r2 [N]; normal_equations(R, t, data, loss, scale2) -> (cost, H, g)."""

    name: str
    score_hypotheses: Callable
    squared_residuals: Callable
    normal_equations: Callable
    # Optional P3P on the device: p3p(samples [B, 3], data) -> (R [M, 3, 3], t [M, 3]) of the valid solutions,
    # in the order of p3p.py (sample-major, 4 slots each). None: numpy's solver.
    p3p: Callable | None = None


NUMPY = Kernels("numpy", numpy_kernels.score_hypotheses, numpy_kernels.squared_residuals,
                numpy_kernels.normal_equations)
_opencl_kernels: Kernels | None = None
_opencl_warned = False


def get_kernels(name: str) -> Kernels:
    """Kernels of backend `name`; "opencl" without a device warns once and gives numpy's."""
    global _opencl_kernels, _opencl_warned
    if name == "numpy":
        return NUMPY
    if name == "opencl":
        if _opencl_kernels is None:
            from imloc.runtime.pose.opencl import OpenCLUnavailable, make_opencl_kernels

            try:
                _opencl_kernels = make_opencl_kernels()
            except OpenCLUnavailable as e:
                if not _opencl_warned:
                    warnings.warn(f"OpenCL backend unavailable ({e}); using numpy", RuntimeWarning, stacklevel=3)
                    _opencl_warned = True
                return NUMPY
        return _opencl_kernels
    raise InputError(f"unknown pose backend {name!r}; known: {', '.join(BACKENDS)}")
