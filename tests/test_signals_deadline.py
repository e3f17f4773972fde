"""core.signals: a stop signal arms a cleanup deadline, so a command whose cleanup blocks ends anyway, in one line."""

import signal
import subprocess
import sys
import time

import pytest


# Ctrl-C as a foreground command gets it (a runner started in the background passes SIGINT on ignored)
def foreground():
    return signal.signal(signal.SIGINT, signal.SIG_DFL)


# A command whose cleanup blocks for good.
BLOCKED_CLEANUP = r"""
import sys, time
from imloc.core import signals
signals.CLEANUP_DEADLINE_S = 1.0
with signals.exit_handlers("imloc pack"):
    try:
        print("ready", flush=True)  # inside the try: a signal that lands while printing meets the cleanup too
        time.sleep(60)
    finally:
        time.sleep(60)  # the blocked cleanup
"""


@pytest.mark.parametrize("sig, code, how", [(signal.SIGINT, 130, "interrupted"),
                                            (signal.SIGTERM, 143, "terminated (SIGTERM)")])
def test_a_blocked_cleanup_ends_at_the_deadline(sig, code, how):
    p = subprocess.Popen([sys.executable, "-c", BLOCKED_CLEANUP], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, preexec_fn=foreground)
    assert p.stdout.readline().strip() == "ready"
    t0 = time.monotonic()
    p.send_signal(sig)
    _, err = p.communicate(timeout=30)
    assert p.returncode == code
    assert time.monotonic() - t0 < 10
    assert err.strip().splitlines() == [f"imloc pack: {how}; cleanup did not finish within 1 s, exiting"]


def test_a_cleanup_that_ends_exits_as_before():
    script = BLOCKED_CLEANUP.replace("time.sleep(60)  # the blocked cleanup", "pass")
    script += "\nprint('after', flush=True)\n"
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=foreground)
    assert p.stdout.readline().strip() == "ready"
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    # the interpreter's own answer to an uncaught Ctrl-C, at once: the deadline never speaks
    assert p.returncode == -signal.SIGINT and "KeyboardInterrupt" in err and "after" not in out
    assert "cleanup did not finish" not in err


def test_handlers_come_back_after_the_block():
    from imloc.core.signals import exit_handlers

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with exit_handlers("imloc x"):
        assert signal.getsignal(signal.SIGINT) is not before[0]
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_the_signal_is_known_when_a_library_swaps_the_exception():
    # Ray's ray.wait turns the Terminated our SIGTERM handler raises into a plain KeyboardInterrupt
    script = r"""
import os, signal
from imloc.core import signals
with signals.exit_handlers("imloc pack"):
    try:
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            signal.pause()
        except KeyboardInterrupt:
            raise KeyboardInterrupt() from None
    except KeyboardInterrupt:
        print(signals.received_stop_signal() == signal.SIGTERM)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30)
    assert out.stdout.strip() == "True", out.stderr
