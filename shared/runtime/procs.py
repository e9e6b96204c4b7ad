"""Stopping a child process: a signal, a grace period, then SIGKILL. No Zenoh, no Rerun: the
benchmarks, the viewers, the scripts and the tests share it."""

from __future__ import annotations

import signal
import subprocess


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
