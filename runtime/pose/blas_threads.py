"""Run the pose loop with single-threaded BLAS. Its matrix products are small (3M x 4 by 4 x n, 6 x n by
n x 6), where OpenBLAS threads cost more than they give, badly so on a busy machine (RESULTS "Figures from
comments"). PoseLib is single-threaded too. Uses numpy's bundled OpenBLAS through ctypes (threadpoolctl does the
same); a no-op where that library is not found."""

from __future__ import annotations

import ctypes
import glob
import os
from contextlib import contextmanager

import numpy as np

_lib = None
_searched = False


def _openblas():
    global _lib, _searched
    if not _searched:
        _searched = True
        libs_dir = os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs")
        for path in sorted(glob.glob(os.path.join(libs_dir, "libscipy_openblas*"))):
            try:
                lib = ctypes.CDLL(path)
                get, put = lib.scipy_openblas_get_num_threads64_, lib.scipy_openblas_set_num_threads64_
            except (OSError, AttributeError):
                continue
            get.restype = ctypes.c_int
            put.argtypes = [ctypes.c_int]
            _lib = (get, put)
            break
    return _lib


@contextmanager
def single_threaded_blas():
    lib = _openblas()
    if lib is None:
        yield
        return
    get, put = lib
    before = get()
    put(1)
    try:
        yield
    finally:
        put(before)
