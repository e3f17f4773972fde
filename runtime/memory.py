"""Process memory policy of the device: what a process that localizes sets once, before it opens maps and models.

`imloc localize` calls `limit_heap_growth` first; an application embedding the `Localizer` may call it too.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# glibc's mmap threshold grows with every large block freed, after which the per-query numpy arrays (MNN similarity,
# images) come from the heap and stay resident as fragments; fixed, big blocks go back to the system when freed
# (peak RSS lower, poses identical: RESULTS "Footprint and int8 models").
M_MMAP_THRESHOLD = -3  # mallopt parameter number (malloc.h)
MMAP_THRESHOLD_BYTES = 256 * 1024


def limit_heap_growth() -> bool:
    """Fix glibc's mmap threshold for this process (a no-op elsewhere, or when MALLOC_MMAP_THRESHOLD_ is set).
    Returns whether it was applied."""
    if os.environ.get("MALLOC_MMAP_THRESHOLD_") or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
