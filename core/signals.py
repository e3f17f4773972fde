"""Signals: a command stops promptly on SIGTERM as on Ctrl-C (its `finally` blocks remove temporary files and stop
worker pools), and pool workers never outlive the process that started them.

- `exit_handlers(prog)`: while a CLI command runs, SIGTERM raises `Terminated` (a KeyboardInterrupt) in the main
  thread, and either stop signal arms a deadline: cleanup that has not ended CLEANUP_DEADLINE_S later (a library
  blocking on the way out) ends the process with the signal's exit status and one line, instead of a hang.
- `restore_exit_handlers()`: after a library replaced that handler: pycolmap's glog (at import) and Ray (at
  `ray.init`) install their own, which print a C++ stack dump on SIGTERM and skip every cleanup.
- `die_with_parent(parent_pid)`: in a forked worker: killed when the parent dies, however it died (kill -9
  included: Linux `prctl(PR_SET_PDEATHSIG)`), ended at once by SIGTERM, deaf to the Ctrl-C its process group gets
  (the parent stops the pool instead of every worker printing a traceback).
- `reap_descendants()`: for process trees this process does not start itself (a local Ray instance: its agents
  outlive a killed driver by a minute): a watcher that SIGKILLs every descendant once this process is gone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

PR_SET_PDEATHSIG = 1  # linux/prctl.h


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C (a KeyboardInterrupt, so no `except Exception` swallows it)."""


_active = 0  # exit_handlers blocks open (in the main thread)
_prog = "imloc"  # the command that names the deadline's line
# Once a stop signal arrived, cleanup gets this long: a library that blocks on the way out (a process pool's shutdown
# waits on other processes) must not turn Ctrl-C into a hang.
CLEANUP_DEADLINE_S = 10.0
_deadline_armed = False
_received: int | None = None  # the stop signal that arrived, if one did


def received_stop_signal() -> int | None:
    """SIGTERM or SIGINT once one arrived inside `exit_handlers` (libraries that catch the KeyboardInterrupt and raise
    a plain one lose `Terminated`: Ray's `ray.wait` does), else None."""
    return _received


def _arm_deadline(code: int, how: str) -> None:
    """After a stop signal: end the process `CLEANUP_DEADLINE_S` later if it has not ended by then (daemon thread: a
    normal exit does not wait for it). Writes are atomic, so what is left is at most a temporary file."""
    global _deadline_armed
    if _deadline_armed:
        return
    _deadline_armed = True
    line = f"{_prog}: {how}; cleanup did not finish within {CLEANUP_DEADLINE_S:g} s, exiting\n".encode()

    def end() -> None:
        time.sleep(CLEANUP_DEADLINE_S)
        os.write(2, line)
        os._exit(code)

    threading.Thread(target=end, name="imloc-stop-deadline", daemon=True).start()


def _raise_terminated(signum, frame) -> None:
    global _received
    _received = signal.SIGTERM
    _arm_deadline(143, "terminated (SIGTERM)")
    raise Terminated()


def _raise_interrupted(signum, frame) -> None:
    global _received
    _received = _received or signal.SIGINT
    _arm_deadline(130, "interrupted")
    raise KeyboardInterrupt()


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def exit_handlers(prog: str = "imloc") -> Iterator[None]:
    """SIGTERM raises `Terminated`, SIGINT `KeyboardInterrupt` inside the block, each arming the cleanup deadline
    (main thread only; elsewhere a no-op); the previous handlers come back after it. `prog` names the deadline's
    line."""
    global _active, _prog, _received
    if not _in_main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    previous_int = signal.getsignal(signal.SIGINT)
    if previous_int is not signal.SIG_IGN:  # a job started in the background ignores Ctrl-C: it still does
        signal.signal(signal.SIGINT, _raise_interrupted)
    _active += 1
    _prog, _received = prog, None
    try:
        yield
    finally:
        _active -= 1
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
        if previous_int is not signal.SIG_IGN:
            signal.signal(signal.SIGINT, previous_int if previous_int is not None else signal.default_int_handler)


def restore_exit_handlers() -> None:
    """Inside `exit_handlers`: install its SIGTERM handler again over one a library put in its place (a native
    library's is invisible to `signal.getsignal`, so it is installed whatever that says)."""
    if _active and _in_main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)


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


# The watcher: records this process's descendants every POLL_S and SIGKILLs those still alive (same start time: not
# a reused PID) once this process is gone. It ignores SIGINT/SIGTERM sent to the group: it must outlive its parent.
_REAPER = r"""
import os, signal, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
root, me, poll = int(sys.argv[1]), os.getpid(), float(sys.argv[2])

def children(pid):
    try:
        return [int(c) for t in os.listdir(f"/proc/{pid}/task")
                for c in open(f"/proc/{pid}/task/{t}/children").read().split()]
    except OSError:
        return []

def started(pid):
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None

seen = {}
while os.getppid() == root:
    todo = [root]
    while todo:
        for c in children(todo.pop()):
            if c != me:
                seen.setdefault(c, started(c))
                todo.append(c)
    time.sleep(poll)
for pid, start in seen.items():
    if start is not None and started(pid) == start:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
"""
REAPER_POLL_S = 0.2


_reaper: subprocess.Popen | None = None


def reap_descendants() -> subprocess.Popen | None:
    """Start the watcher, once per process (Linux: it reads /proc); None elsewhere."""
    global _reaper
    if not sys.platform.startswith("linux"):
        return None
    if _reaper is None or _reaper.poll() is not None:
        _reaper = subprocess.Popen([sys.executable, "-c", _REAPER, str(os.getpid()), str(REAPER_POLL_S)],
                                   stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return _reaper
