"""Child processes: stopping one (a signal, a grace period, then SIGKILL) and tying one to its
parent's life (die_with_parent). No Zenoh, no Rerun: teleop run, --repeat, the benchmarks, the
viewers, the scripts and the tests share it."""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
from collections.abc import Callable


def stop_process(p: subprocess.Popen, grace_s: float, sig: int = signal.SIGTERM) -> int:
    """Send sig to p if it still runs, give it grace_s to exit, then SIGKILL. Reaps p and returns
    its exit code (negative: the signal that ended it)."""
    if p.poll() is None:
        p.send_signal(sig)
        try:
            return p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
    return p.wait()


PR_SET_PDEATHSIG = 1


def die_with_parent() -> Callable[[], None] | None:
    """preexec_fn: SIGTERM this child when its parent dies (Linux PR_SET_PDEATHSIG), so a parent
    killed with -9 (teleop run, a --repeat service) leaves no child running on. The foreign function
    is looked up here, before the fork. None off Linux."""
    if not sys.platform.startswith("linux"):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    parent = os.getpid()
    term = int(signal.SIGTERM)

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, term, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os.kill(os.getpid(), term)

    return preexec
