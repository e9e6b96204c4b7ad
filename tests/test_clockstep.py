"""A real process whose wall clock steps +2.5 s and then back -2.5 s mid-run (libfaketime with a
timestamp file re-read on every call, CLOCK_MONOTONIC not faked): its rt.Ticker loop at 20 Hz neither
bursts nor stalls, it sees the steps, and its ClockTracker against a real peer clock service over
Zenoh re-bases on each within about a second, never answering with a mixture of before and after.
`pytest -s` prints the measured numbers. faketime_prefix / write_shift step any process the same way
(e.g. a whole slave under tests/launch.py's run_roles)."""

from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from teleop.shared.commands.orchestrate import free_port
from teleop.shared.runtime.session import SessionOptions, open_session, serve_clock

NAME = "clockstep"
TS = 0.05
STEP = 2.5
STEP_AT = (2.0, 4.0)  # seconds after the loop starts: +STEP, then back to +0 (a -STEP step)
DURATION = 7.0  # libfaketime notices a step up to 1 s late (its cache, see faketime_prefix)


def _libfaketime() -> str | None:
    if shutil.which("faketime") is None and os.geteuid() == 0 and shutil.which("apt-get"):
        subprocess.run(["apt-get", "install", "-y", "-q", "faketime"], capture_output=True, check=False)
        if shutil.which("faketime") is None:
            subprocess.run(["apt-get", "update", "-q"], capture_output=True, check=False)
            subprocess.run(["apt-get", "install", "-y", "-q", "faketime"], capture_output=True, check=False)
    libs = sorted(glob.glob("/usr/lib/*/faketime/libfaketime.so.1") + glob.glob("/usr/lib/faketime/libfaketime.so.1")
                  + glob.glob("/usr/local/lib/faketime/libfaketime.so.1"))
    return libs[0] if libs else None


CHILD = """
import json, sys, time
from teleop.shared.runtime.node import ClockTracker
from teleop.shared.runtime.rt import Ticker, request_realtime
from teleop.shared.runtime.session import SessionOptions, open_session
ep, key, Ts, duration, rt = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
with open_session(SessionOptions(mode="client", connect=[ep]), "slave", timeout_s=10) as s:
    realtime = request_realtime(lock_memory=False) if rt == "1" else {"requested": False}
    tracker = ClockTracker(s, key)
    assert tracker.sync(8)
    tracker.start()
    N = round(duration / Ts)
    ticker = Ticker(time.time() + 0.3, Ts)
    print(json.dumps({"running": True, "epoch_mono": ticker.epoch}), flush=True)
    rows = []
    for n in range(N):
        start = ticker.wait(n)
        m0 = time.monotonic(); w = time.time(); m1 = time.monotonic()
        snap = tracker.snapshot()
        rows.append((n, start, ticker.due(n), w - (m0 + m1) / 2, tracker.offset(), tracker.stepping,
                     snap["bound"], m1 - m0, time.monotonic() - start))
        ticker.done()
    out = {"rows": rows, "ticker_events": ticker.drain_events(), "tracker_events": tracker.drain_events(),
           "timing": ticker.stats.summary(), "clock": tracker.snapshot(), "realtime": realtime}
    tracker.close()
print(json.dumps(out), flush=True)
"""


def write_shift(path: Path, shift: str) -> None:
    """Set the faked wall clock of every process started with faketime_prefix(path): "+0", "+2.5"."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(shift + "\n")
    os.replace(tmp, path)  # atomic: the child never reads a half-written file


def faketime_prefix(rc: Path, no_cache: bool = False) -> list[str] | None:
    """Command prefix running a process whose CLOCK_REALTIME follows the offset in `rc` (written with
    write_shift; the file is re-read at most 1 s after a change), its CLOCK_MONOTONIC real.
    no_cache=True re-reads it on every clock read, but libfaketime's uncached read is not thread-safe:
    with two threads reading the clock, about 1 reading in 5000 comes back unshifted (measured with
    libfaketime 0.9.10), which a process rightly reports as two wall-clock steps. For launch.run_roles(prefix={"slave": faketime_prefix(rc)}). None without
    libfaketime."""
    lib = _libfaketime()
    if lib is None:
        return None
    if not rc.exists():
        write_shift(rc, "+0")
    cache = ["FAKETIME_NO_CACHE=1"] if no_cache else ["FAKETIME_CACHE_DURATION=1"]
    return ["env", "-u", "FAKETIME", f"LD_PRELOAD={lib}", f"FAKETIME_TIMESTAMP_FILE={rc}", *cache,
            "FAKETIME_DONT_FAKE_MONOTONIC=1", "FAKETIME_FORCE_MONOTONIC_FIX=0"]


def run_child(tmp_path: Path, shifts: list[tuple[float, str]], realtime: bool = True) -> dict:
    """The child's loop under libfaketime; `shifts`: (seconds after the loop's start, "+2.5") written to
    its timestamp file by this process, whose own clock serves as the peer's clock. realtime: the child
    asks for SCHED_FIFO (granted as root), so that the other engineers' load on this 2-core machine
    does not stall it: what is measured is the clock step, not the neighbours."""
    rc = tmp_path / "faketime.rc"
    prefix = faketime_prefix(rc)
    if prefix is None:
        pytest.skip("libfaketime is not installed (apt-get install faketime)")
    ep = f"tcp/127.0.0.1:{free_port()}"
    key = f"teleop/{NAME}/clock/operator"
    with open_session(SessionOptions(mode="router", listen=[ep]), "router") as router:
        q = serve_clock(router, key)  # the peer: this process's real, unstepped clock
        p = subprocess.Popen([*prefix, sys.executable, "-c", CHILD, ep, key, str(TS), str(DURATION),
                              "1" if realtime and os.geteuid() == 0 else "0"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert p.stdout is not None
            first = json.loads(p.stdout.readline() or "{}")
            assert first.get("running"), p.stderr.read() if p.stderr else ""
            t0 = time.monotonic() + 0.3  # the child's loop starts 0.3 s after its first line
            for at, shift in shifts:
                time.sleep(max(0.0, t0 + at - time.monotonic()))
                write_shift(rc, shift)
            out, err = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
        q.undeclare()
    assert p.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def test_wall_clock_steps_do_not_disturb_the_loop_and_are_rebased(tmp_path: Path) -> None:
    res = run_child(tmp_path, [(STEP_AT[0], f"+{STEP}"), (STEP_AT[1], "+0")])
    rows = res["rows"]
    n = np.array([r[0] for r in rows])
    start = np.array([r[1] for r in rows])
    due = np.array([r[2] for r in rows])
    shift = np.array([r[3] for r in rows])
    shift -= shift[0]  # how far the wall clock is off its value at the start (0, then 2.5, then 0)
    offset = np.array([r[4] for r in rows])
    stepping = np.array([r[5] for r in rows])
    assert list(n) == list(range(round(DURATION / TS)))

    # 1. the loop: no burst, no stall, in monotonic time
    gaps = np.diff(start)
    late = start - due
    # 2. the process saw both steps
    jumps = np.flatnonzero(np.abs(np.diff(shift)) > 1.0) + 1
    assert len(jumps) == 2, shift
    up, down = jumps
    assert shift[up] == pytest.approx(STEP, abs=0.01) and shift[down] == pytest.approx(0.0, abs=0.01)
    tev = res["ticker_events"]
    assert [round(e["step_s"], 2) for e in tev] == [STEP, -STEP], tev
    # the ticker reads the wall clock right after waking, the row a little later: same tick or one before
    assert int(n[up]) - tev[0]["tick"] in (0, 1) and int(n[down]) - tev[1]["tick"] in (0, 1), (tev, up, down)
    # 3. the offset to the peer: truth is -shift (peer - local, the peer's clock is not stepped);
    #    re-based after each step, and every answer is either the old or the new offset
    truth = -shift + np.median(offset[:up] + shift[:up])  # plus the (tiny) real offset of the two hosts
    err_ = offset - truth
    bound = np.array([r[6] for r in rows]) + np.array([r[7] for r in rows])  # + the shift reading's width
    rebased = []
    for j, nxt in ((up, down), (down, len(rows))):
        k = j + int(np.flatnonzero(np.abs(err_[j:nxt]) < 0.1)[0])  # first answer that is not the old one
        # until then the old estimate exactly (off by the whole step), from then on the new one within
        # its stated bound: never a mixture of exchanges from before and after
        assert np.all(np.abs(np.abs(err_[j:k]) - STEP) < 0.01), err_[j:k]
        assert np.all(np.abs(err_[k:nxt]) <= bound[k:nxt] + 1e-4), (err_[k:nxt], bound[k:nxt])
        rebased.append((k - j, start[k] - start[j], float(np.abs(err_[k:nxt]).max())))
    ev = res["tracker_events"]
    assert [e["step_s"] for e in ev] == [pytest.approx(-STEP, abs=0.02), pytest.approx(STEP, abs=0.02)], ev
    assert [e["cause"] for e in ev] == ["local", "local"], ev
    assert res["clock"]["steps_detected"] == 2 and res["clock"]["n_steps"] == 2
    s = res["timing"]
    print(f"\n{res['realtime'].get('description', 'realtime: not requested')}")
    print(f"wall clock stepped +{STEP} s at tick {n[up]} and -{STEP} s at tick {n[down]} (seen by the ticker: "
          f"{[(e['tick'], round(e['step_s'], 3)) for e in tev]}); loop at {1 / TS:.0f} Hz on the monotonic clock: "
          f"gaps between ticks min {gaps.min() * 1e3:.1f} ms max {gaps.max() * 1e3:.1f} ms, period error p99 "
          f"{s['period_error_ms']['p99']:.2f} ms max {s['period_error_ms']['max']:.2f} ms, missed "
          f"{s['missed_deadlines']}; offset re-based {rebased[0][1] * 1e3:.0f} ms / {rebased[1][1] * 1e3:.0f} ms "
          f"after the first tick that saw each step ({rebased[0][0]} / {rebased[1][0]} ticks; tracker: first suspect "
          f"to re-base {ev[0]['suspect_s'] * 1e3:.0f} / {ev[1]['suspect_s'] * 1e3:.0f} ms, "
          f"'stepping' on {int(stepping.sum())} ticks); offset error after the re-bases max {rebased[0][2] * 1e3:.2f} / "
          f"{rebased[1][2] * 1e3:.2f} ms (within the stated bound), final {abs(err_[-1]) * 1e6:.0f} us")
    worst = [(int(i), round(float(late[i]) * 1e3, 1)) for i in np.argsort(late)[-5:]]
    print(f"  latest ticks (tick, ms late): {worst}; steps at ticks {int(n[up])}, {int(n[down])}")
    # A wall-clock step would show as ticks started before their monotonic due time (a burst: -2.5 s
    # makes every tick for 2.5 s due at once) or as one stall of the step's size (+2.5 s). Lateness
    # from a loaded machine is neither: the ticker then runs the missed ticks at once (the loops are
    # step-indexed and must not skip k): no tick before its due time is the no-burst test.
    assert late.min() >= -1e-4, (late.min(), int(np.argmin(late)))
    assert late.max() < STEP / 5, late.max()
    assert all(dt < 1.0 for _, dt, _ in rebased), rebased


GIL_CHILD = """
import json, sys, threading, time
from teleop.shared.runtime.rt import sleep
sys.setswitchinterval(0.005)
stop = False
def hog():  # each sum() is ~1.5 ms in C with the GIL held; between calls it drops the GIL when asked
    while not stop:
        sum(range(100000))
threading.Thread(target=hog, daemon=True).start()
late, t0 = [], time.monotonic() + 0.1
for n in range(1, 61):
    sleep(max(t0 + n * 0.05 - time.monotonic(), 0.0))
    late.append(time.monotonic() - (t0 + n * 0.05))
stop = True
print(json.dumps(sorted(late)))
"""


def _gil_wake(prefix: list[str]) -> list[float]:
    r = subprocess.run([*prefix, sys.executable, "-c", GIL_CHILD], capture_output=True, text=True, timeout=60,
                       check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _guide_faketime() -> list[str] | None:
    """The words before `teleop` in deploy/README.md's clock-shift block (section 6), as a prefix."""
    if _libfaketime() is None:
        return None
    from test_runbook import guide_blocks  # the runbook test's reading of the guide

    (cmd,) = next(b.commands for b in guide_blocks() if b.step == "clockshift")
    words = cmd.split()
    return ["env", *words[:words.index("teleop")]]


@pytest.mark.parametrize("recipe", ["timestamp-file", "the guide's"])
def test_our_libfaketime_recipes_leave_the_gil_handover_alone(tmp_path: Path, recipe: str) -> None:
    """A thread waking from a timed wait while another holds the GIL gets it when the switch interval
    (5 ms) forces the holder to drop it: that bounds how late any of our loops can start. libfaketime
    0.9.10's "monotonic fix" (on by default with glibc 2.36) gets the timeout of the GIL's timed wait on
    its CLOCK_MONOTONIC condition variable wrong. Measured with this child: the median wake-up was
    14.9 ms with the fix on against 6.8 ms without libfaketime (0.3-0.5 ms against 5.2 ms behind a
    pure-Python holder), and under the guide's recipe the operator's loop started 8-37 ms late in the
    runbook test (a master sample late at the slave, ~1 run in 6).
    Every recipe we use (the guide's, tests/test_multihost.py's and faketime_prefix) turns the fix off
    (FAKETIME_FORCE_MONOTONIC_FIX=0): the wake-ups must then look as they do without libfaketime."""
    prefix = faketime_prefix(tmp_path / "faketime.rc") if recipe == "timestamp-file" else _guide_faketime()
    if prefix is None:
        pytest.skip("libfaketime is not installed (apt-get install faketime)")
    assert "FAKETIME_FORCE_MONOTONIC_FIX=0" in prefix
    bare, faked = _gil_wake([]), _gil_wake(prefix)
    med_bare, med_faked = bare[len(bare) // 2], faked[len(faked) // 2]
    print(f"\nwake-up behind a GIL holder, median / max: without libfaketime {med_bare * 1e3:.2f} / "
          f"{bare[-1] * 1e3:.2f} ms, {recipe} {med_faked * 1e3:.2f} / {faked[-1] * 1e3:.2f} ms")
    assert med_bare > 0.002, bare  # the hog does hold the GIL: the waker waits for the forced switch
    assert 0.5 * med_bare < med_faked < 2.0 * med_bare, (med_bare, med_faked)
