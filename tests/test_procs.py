import signal
import subprocess
import sys
import time

from teleop.shared.runtime.procs import stop_process

# the child says "ready" once its handlers are in place, then waits to be stopped
CHILD = """
import signal, sys, time
if sys.argv[1] == "ignore":
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
try:
    print("ready", flush=True)
    time.sleep(30)
except KeyboardInterrupt:
    sys.exit(3)
"""


def _child(mode: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", CHILD, mode], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None and p.stdout.readline() == "ready\n"
    return p


def test_a_child_that_obeys_ends_by_the_signal():
    p = _child("obey")
    t0 = time.monotonic()
    assert stop_process(p, 5.0) == -signal.SIGTERM
    assert time.monotonic() - t0 < 4.0 and p.returncode == -signal.SIGTERM
    p.stdout.close()
    p = _child("obey")
    assert stop_process(p, 5.0, signal.SIGINT) == 3  # its own exit code, after its own cleanup
    p.stdout.close()


def test_a_child_that_ignores_the_signal_is_killed_after_the_grace():
    p = _child("ignore")
    t0 = time.monotonic()
    assert stop_process(p, 0.5) == -signal.SIGKILL
    assert 0.5 <= time.monotonic() - t0 < 4.0
    p.stdout.close()


def test_a_child_that_already_ended_keeps_its_exit_code():
    p = subprocess.Popen([sys.executable, "-c", "raise SystemExit(7)"])
    p.wait()
    assert stop_process(p, 0.5) == 7
