import contextlib
import signal
import subprocess
import sys
import time
from pathlib import Path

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


def _burst(p: subprocess.Popen, n: int = 300) -> None:
    for _ in range(n):
        try:
            p.send_signal(signal.SIGTERM)
        except ProcessLookupError:
            return


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True, check=False).stdout
    return [int(x) for x in out.split()]


def test_a_repeat_service_survives_a_burst_of_sigterms(tmp_path) -> None:
    """`teleop slave --repeat` under 300 SIGTERMs: its signals go through procs.stop_on_signals (a thread
    passes the stop to its session child), so it exits 0 having stopped it, every time."""
    import os

    from teleop.shared.commands.orchestrate import free_port

    for i in range(3):
        log = tmp_path / f"svc{i}.log"
        with open(log, "w") as f:
            svc = subprocess.Popen([sys.executable, "-m", "teleop.shared.cli", "slave", "--scenario", "fast",
                                    "--name", f"burst{os.getpid()}{i}", "--insecure", "--mode", "client",
                                    "--connect", f"tcp/127.0.0.1:{free_port()}", "--wait-router", "30",
                                    "--repeat", "--runs-dir", str(tmp_path / f"runs{i}")],
                                   stdout=f, stderr=subprocess.STDOUT)
        try:
            end = time.time() + 60
            while not (kids := _children(svc.pid)) and time.time() < end:
                time.sleep(0.1)
            assert kids, log.read_text()
            time.sleep(1.0)  # the child is importing / waiting for its router
            _burst(svc)
            assert svc.wait(30) == 0, log.read_text()[-2000:]
            assert "stopped after 0 session(s)" in log.read_text()
            assert all(not os.path.exists(f"/proc/{k}") or Path(f"/proc/{k}/stat").read_text().split()[2] == "Z"
                       for k in kids), log.read_text()
        finally:
            if svc.poll() is None:
                svc.kill()
                svc.wait()
            for k in _children(svc.pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(k, signal.SIGKILL)


def test_teleop_run_survives_a_burst_of_sigterms(tmp_path) -> None:
    """`teleop run` under 300 SIGTERMs mid-run: one Interrupted at the next poll (procs.stop_on_signals,
    not a handler raising wherever the main thread is), the processes stopped, exit 128 + 15, the
    results written."""
    import json

    for i in range(2):
        out = tmp_path / f"run{i}"
        p = subprocess.Popen([sys.executable, "-m", "teleop.shared.cli", "run", "--scenario", "fast", "--duration", "30",
                              "--out", str(out), "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            end = time.time() + 90
            while time.time() < end and not (out / "parts" / "slave.log").exists():
                time.sleep(0.1)
            end = time.time() + 90  # running: the slave has logged its start line
            while time.time() < end and "run " not in (out / "parts" / "slave.log").read_text():
                time.sleep(0.1)
            time.sleep(1.0)
            _burst(p)
            _, err = p.communicate(timeout=90)
            assert p.returncode == 128 + signal.SIGTERM, err[-2000:]
            doc = json.loads((out / "parts" / "orchestrator.json").read_text())
            assert all(c["rc"] is not None for c in doc["children"]), doc["children"]
            assert [e["kind"] for e in doc["events"]].count("interrupted") == 1
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
