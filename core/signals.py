"""Signals: a command stops promptly on SIGTERM as on Ctrl-C (its `finally` blocks remove temporary files and stop
worker pools), and pool workers never outlive the process that started them.

- `exit_handlers()`: while a CLI command runs, SIGTERM raises `Terminated` (a KeyboardInterrupt) in the main thread.
- `restore_exit_handlers()`: after importing a native library that installs its own handlers: pycolmap's glog
  handler prints a C++ stack dump on SIGTERM and skips every cleanup.
- `die_with_parent(parent_pid)`: in a forked worker: killed when the parent dies, however it died (kill -9
  included: Linux `prctl(PR_SET_PDEATHSIG)`), ended at once by SIGTERM, deaf to the Ctrl-C its process group gets
  (the parent stops the pool instead of every worker printing a traceback).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

PR_SET_PDEATHSIG = 1  # linux/prctl.h


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C (a KeyboardInterrupt, so no `except Exception` swallows it)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def exit_handlers() -> Iterator[None]:
    """SIGTERM raises `Terminated` inside the block (main thread only; elsewhere a no-op); the previous
    handler comes back after it."""
    if not _in_main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def restore_exit_handlers() -> None:
    """Re-install Python's SIGTERM handler over one a native import replaced (Python still reports its own)."""
    if _in_main_thread():
        handler = signal.getsignal(signal.SIGTERM)
        if callable(handler):
            signal.signal(signal.SIGTERM, handler)


def die_with_parent(parent_pid: int) -> None:
    """Call first thing in a forked pool worker (see the module docstring)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the parent's handlers still stop the pool on SIGTERM/SIGINT
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
