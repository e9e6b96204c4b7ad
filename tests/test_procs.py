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


SIGNAL_CHILD = """
import sys, threading
from teleop.shared.runtime.procs import stop_on_signals
stop, seen = threading.Event(), []
if sys.argv[1] == "lambda":  # the monitor's old way: a Python handler that sets the Event itself
    import signal
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, lambda *_: stop.set())
else:
    stop_on_signals(lambda names: (seen.extend(names), stop.set()))
print("ready", flush=True)
while not stop.wait(0.001):  # the main thread lives inside the Event, as the monitor's does
    pass
print("stopped", seen[:1], flush=True)
"""


def test_stop_on_signals_survives_a_burst_of_signals():
    """A burst of SIGTERMs (PR_SET_PDEATHSIG sends one per exiting thread of a dead parent) stops a
    process whose main thread waits on the stop Event: stop_on_signals sets it from its own thread.
    Measured with this child and burst: a handler that sets the Event itself (`teleop monitor` until
    now: how CI's test_children_die_with_a_killed_orchestrator hung it) hung in 1 run of 6."""
    for _ in range(5):
        p = subprocess.Popen([sys.executable, "-c", SIGNAL_CHILD, "wakeup"], stdout=subprocess.PIPE, text=True)
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        for _ in range(200):
            try:
                p.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                break
        try:
            out, _ = p.communicate(timeout=5)
        finally:
            if p.poll() is None:
                p.kill()
        assert p.returncode == 0 and "stopped ['SIGTERM']" in out, (p.returncode, out)
