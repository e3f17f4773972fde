"""Flush denormal floats to zero while ONNX Runtime runs on the calling thread (x86-64 Linux).

Softmax over thousands of keypoints underflows to denormal numbers (exp(x - max) below 1.2e-38), and
x86 cores take a microcode assist on every denormal operand or result: LightGlue on real frames runs far slower
than on random inputs of the same size (docs/COMPONENTS.md "Export", "Denormals").
ONNX Runtime's `session.set_denormal_as_zero` sets FTZ/DAZ on its pool threads, but the thread that calls
`run` does a share of every parallel op (all of it with one thread); `flush_denormals()` sets the two MXCSR
bits on that thread for the duration of a call and restores them afterwards. Creating a session with that
option may also set them, for good, on the creating thread (measured with ORT 1.32): `keep_fp_state()`
around session creation undoes that, so the caller's own floating-point state is never changed.
Results change only for values below 1.2e-38. Elsewhere (other CPUs or C libraries) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
import sys
from collections.abc import Iterator
from contextlib import contextmanager

_MXCSR_OFFSET = 28  # glibc x86-64 fenv_t: the 28-byte x87 environment, then the 32-bit MXCSR
_FTZ_DAZ = 0x8000 | 0x0040  # MXCSR flush-to-zero (bit 15) and denormals-are-zero (bit 6)
_ENV_BYTES = 64  # >= sizeof(fenv_t) (32 on glibc x86-64)


def _load_libm():
    if not (sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64")):
        return None
    name = ctypes.util.find_library("m")
    try:
        lib = ctypes.CDLL(name or "libm.so.6")
        lib.fegetenv.argtypes = lib.fesetenv.argtypes = [ctypes.c_void_p]
        return lib
    except (OSError, AttributeError):
        return None


_LIBM = _load_libm()


def supported() -> bool:
    """Whether `flush_denormals` changes anything on this machine."""
    return _LIBM is not None


def _get_env():
    """The calling thread's fenv_t as a buffer, or None where unsupported or unreadable."""
    if _LIBM is None:
        return None
    env = ctypes.create_string_buffer(_ENV_BYTES)
    return env if _LIBM.fegetenv(env) == 0 else None


def mxcsr() -> int | None:
    """The calling thread's MXCSR register (None where unsupported); for tests and diagnostics."""
    env = _get_env()
    return None if env is None else int.from_bytes(env.raw[_MXCSR_OFFSET:_MXCSR_OFFSET + 4], "little")


@contextmanager
def keep_fp_state() -> Iterator[None]:
    """The calling thread's floating-point environment (MXCSR included) is restored when the block ends."""
    saved = _get_env()
    try:
        yield
    finally:
        if saved is not None:
            _LIBM.fesetenv(saved)


@contextmanager
def flush_denormals() -> Iterator[None]:
    """Within the block, the calling thread flushes denormal results and inputs to zero."""
    with keep_fp_state():
        env = _get_env()
        if env is not None:
            bits = int.from_bytes(env.raw[_MXCSR_OFFSET:_MXCSR_OFFSET + 4], "little") | _FTZ_DAZ
            ctypes.memmove(ctypes.addressof(env) + _MXCSR_OFFSET, bits.to_bytes(4, "little"), 4)
            _LIBM.fesetenv(env)
        yield
