"""`--repeat`: a channel or slave as a service that runs session after session (issue 13).

Each session is a fresh child process (`teleop ROLE ...` without --repeat): nothing of one run's
state (mailbox, supervisor, controller registers, sealing nonce) can leak into the next, and a crash
loses one session, not the service. The child waits for the next start without limit, serves the
results of every run in --runs-dir while it waits, and exits after its run; this loop then starts
the next one. What each exit means here:

  0, 130, 5 (held)     the session ended: start the next
  2                    bad configuration: stop with 2 (systemd: RestartPreventExitStatus=2)
  3                    no router within --wait-router: say so, try again after RETRY_S
  anything else        the child crashed: say so, start a fresh one

Every child is given --skip-run for the runs its predecessors were in: it never takes the start of a
finished run (the leader may still republish it) nor rejoins one it crashed out of.

CRASH_LIMIT crashes within CRASH_WINDOW_S end the loop with 1, so systemd's own start limit applies.
SIGTERM, SIGINT and SIGHUP are passed to the child, which writes its results; then the loop exits 0
(procs.stop_on_signals: a thread of its own reads them, so a burst of them cannot interrupt the loop).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from .procs import die_with_parent, stop_on_signals
from .results import latest_run

RETRY_S = 5.0
CRASH_LIMIT = 5
CRASH_WINDOW_S = 60.0
ENDED = (0, 130, 5)


def child_argv(role: str, argv: list[str]) -> list[str]:
    """The child's command: this one without --repeat, waiting for its start without limit."""
    rest = list(argv)
    if rest and rest[0] == role:
        rest = rest[1:]
    rest = [a for a in rest if a != "--repeat"]
    return [sys.executable, "-m", "teleop.shared.cli", role, *rest, "--wait-start", "inf"]


def run_repeated(role: str, args: argparse.Namespace) -> int:
    runs_dir: Path | None = getattr(args, "runs_dir", None)
    if runs_dir is None:
        print(f"teleop {role}: --repeat needs --runs-dir DIR (a folder per run; a service must not "
              "overwrite its last run)", file=sys.stderr)
        return 2
    base = child_argv(role, getattr(args, "argv", None) or sys.argv[1:])
    stop = False
    child: subprocess.Popen | None = None

    def on_stop(_names: list[str]) -> None:  # the signal thread (procs.stop_on_signals), not a handler
        nonlocal stop
        stop = True
        c = child
        if c is not None and c.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                c.send_signal(signal.SIGTERM)

    stop_on_signals(on_stop)
    skip: list[str] = []
    crashes: list[float] = []
    sessions = 0
    preexec = die_with_parent()  # a service killed with -9 leaves no session process behind
    print(f"teleop {role}: serving sessions of {args.name!r} one after another; results in {runs_dir}/<run-id>/",
          file=sys.stderr, flush=True)
    while not stop:
        before = latest_run(runs_dir)
        cmd = base + [a for rid in skip for a in ("--skip-run", rid)]
        child = subprocess.Popen(cmd, preexec_fn=preexec)  # noqa: PLW1509 - prctl only, no locks taken
        rc = child.wait()
        after = latest_run(runs_dir)
        ran = after is not None and after != before
        sessions += ran
        if ran:  # the next child never takes this run's start again (republished, or a crash in it)
            skip = (skip + [after])[-8:]  # type: ignore[list-item]
        if stop:
            break
        if rc == 2:
            print(f"teleop {role}: the session process refused its configuration (exit 2); not repeating",
                  file=sys.stderr, flush=True)
            return 2
        if rc in ENDED or rc == 4:
            continue
        if rc == 3:
            print(f"teleop {role}: no router; trying again in {RETRY_S:g} s", file=sys.stderr, flush=True)
            _sleep(RETRY_S, lambda: stop)
            continue
        now = time.monotonic()
        crashes = [t for t in crashes if now - t < CRASH_WINDOW_S] + [now]
        print(f"teleop {role}: the session process ended with {rc}"
              + (f" in run {after}; the next one will not rejoin it" if ran else "")
              + f" ({len(crashes)} in {CRASH_WINDOW_S:g} s)", file=sys.stderr, flush=True)
        if len(crashes) >= CRASH_LIMIT:
            print(f"teleop {role}: {CRASH_LIMIT} crashes within {CRASH_WINDOW_S:g} s; giving up (exit 1)",
                  file=sys.stderr, flush=True)
            return 1
        _sleep(1.0, lambda: stop)
    print(f"teleop {role}: stopped after {sessions} session(s)", file=sys.stderr, flush=True)
    return 0


def _sleep(s: float, stopped: Callable[[], bool]) -> None:
    """Polls the stop flag (set from the signal thread of procs.stop_on_signals)."""
    end = time.monotonic() + s
    while time.monotonic() < end and not stopped():
        time.sleep(0.1)
