"""When a fork process pool is safe to use."""

from __future__ import annotations

import multiprocessing
import sys

_thread_pools_started = False


def note_thread_pools_started() -> None:
    """Record that this process now runs native thread pools (an ONNX Runtime session was opened)."""
    global _thread_pools_started
    _thread_pools_started = True


def fork_pool_is_safe() -> bool:
    """Forking is unsafe once torch is loaded or an ONNX Runtime session is open: their native thread pools
    do not survive a fork and the children hang at 0 % CPU (seen when `imloc demo` exports models and then
    packs, and when a benchmark packs with triangulated depth after localizing)."""
    return (
        "fork" in multiprocessing.get_all_start_methods()
        and "torch" not in sys.modules
        and not _thread_pools_started
    )
