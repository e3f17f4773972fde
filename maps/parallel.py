"""When a fork process pool is safe to use."""

from __future__ import annotations

import multiprocessing
import sys


def fork_pool_is_safe() -> bool:
    """Forking is unsafe once torch is loaded: its OpenMP/intra-op thread pools do not survive a fork
    and the children hang at 0 % CPU (seen when `imloc demo` exports models, then packs)."""
    return "fork" in multiprocessing.get_all_start_methods() and "torch" not in sys.modules
