"""Interrupting a command mid-run in a test: wait until it has written something, then send it a signal."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable


def interrupt_when(proc: subprocess.Popen, ready: Callable[[], bool], sig: int, what: str,
                   check: Callable[[], None] | None = None, timeout_s: float = 60.0) -> tuple[str, str]:
    """Send ``sig`` to ``proc`` once ``ready()`` holds (it must within ``timeout_s``, ``what`` naming it), after
    ``check()`` where given (an assertion mid-run). Returns the process's (stdout, stderr); a process that
    outlives the test is killed."""
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not ready():
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        assert ready(), f"no {what} within {timeout_s:g} s"
        if check is not None:
            check()
        proc.send_signal(sig)
        return proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
