"""Compute backends of the robust loop: each is a `kernels.Kernels` (numpy's, OpenCL's); the loop itself is
shared. `poselib` is not a backend of this loop but a reference estimator behind the same public interface."""

from __future__ import annotations

import warnings

from imloc.core.errors import InputError
from imloc.runtime.pose import numpy_kernels
from imloc.runtime.pose.kernels import Kernels

BACKENDS = ("numpy", "opencl", "poselib")
NUMPY = numpy_kernels.KERNELS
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
