"""Real-time loop timing with a simulated clock: absolute deadlines, no drift, missed deadlines;
ticks on the monotonic clock whatever the wall clock does; bounded statistics; --realtime."""

import itertools
import json
import os
import shutil
import subprocess
import sys

import pytest
from teleop.shared.runtime.rt import PeriodStats, Ticker, WallWatch, describe_realtime, request_realtime


class FakeClock:
    def __init__(self, t0: float = 100.0):
        self.t = t0
        self.overshoot = 0.0002  # every sleep wakes a little late

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += max(dt, 0.0) + self.overshoot


class SteppedWall:
    """A wall clock = monotonic + offset, the offset stepped by the test."""

    def __init__(self, mono: FakeClock, offset: float):
        self.mono, self.offset = mono, offset

    def __call__(self) -> float:
        return self.mono() + self.offset


def test_deadlines_are_absolute_no_drift():
    clk = FakeClock()
    tick = Ticker(epoch=100.0, Ts=0.05, clock=clk, sleep=clk.sleep)
    starts = []
    for n in range(1000):
        starts.append(tick.wait(n))
        clk.t += 0.003  # the work of a tick
        tick.done()
    # tick n starts within the overshoot of epoch + n Ts, even after 1000 periods
    for n, t in enumerate(starts):
        assert 0.0 <= t - (100.0 + n * 0.05) < 0.001
    s = tick.stats.summary()
    assert s["ticks"] == 1000 and s["missed_deadlines"] == 0
    assert s["period_error_ms"]["max"] < 1.0


def test_an_overrun_is_a_missed_deadline_and_the_loop_catches_up():
    clk = FakeClock()
    tick = Ticker(epoch=100.0, Ts=0.05, clock=clk, sleep=clk.sleep)
    for n in range(10):
        tick.wait(n)
        clk.t += 0.12 if n == 3 else 0.001  # tick 3 overruns by more than two periods
        tick.done()
    # tick 3 ends after tick 4 is due, and tick 4, started late, ends after tick 5 is due
    assert tick.stats.missed == 2
    # ticks 4 and 5 were already due: they start at once (late), tick 6 is on time again
    errs = tick.stats.errors
    assert errs[4] > 0.02 and errs[5] > 0.0 and errs[6] < 0.001
    assert errs[-1] == tick.stats.last_error == errs[9]


class CountingClock(FakeClock):
    """Records how the ticker waits: timed sleeps (time off the CPU) and spin turns (sleep(0))."""

    def __init__(self) -> None:
        super().__init__()
        self.overshoot = 0.00007  # a timed wait's median overshoot, measured here
        self.slept = 0.0
        self.spins = 0

    def sleep(self, dt: float) -> None:
        if dt > 0:
            self.slept += dt + self.overshoot
            self.t += dt + self.overshoot
        else:
            self.spins += 1
            self.t += 0.000002  # one sched_yield turn


def test_a_1khz_loop_sleeps_all_but_the_last_spin_window():
    """At Ts = 1 ms with 0.2 ms of work a tick has 0.8 ms to wait: all of it but Ticker.SPIN_S is a
    timed sleep (the old rule spun whenever < 2 ms remained: a whole core at 1 kHz), and the loop still
    starts each tick within the overshoot of its deadline."""
    clk = CountingClock()
    tick = Ticker(epoch=100.0, Ts=0.001, clock=clk, sleep=clk.sleep, watch_wall=False)
    n_ticks, work = 2000, 0.0002
    for n in range(n_ticks):
        t = tick.wait(n)
        assert 0.0 <= t - (100.0 + n * 0.001) < 1e-4
        clk.t += work
        tick.done()
    idle = n_ticks * (0.001 - work)
    assert clk.slept >= idle - n_ticks * Ticker.SPIN_S
    assert clk.slept / idle > 0.55
    assert clk.spins / n_ticks < (Ticker.SPIN_S - clk.overshoot) / 0.000002 + 2
    assert tick.stats.summary()["missed_deadlines"] == 0


def test_period_stats_pure():
    p = PeriodStats(0.05)
    p.record(due=1.0, start=1.001, end=1.01)
    p.record(due=1.05, start=1.05, end=1.2)
    assert p.missed == 1 and p.ticks == 2
    assert abs(p.summary()["period_error_ms"]["max"] - 1.0) < 1e-9


def test_period_stats_memory_is_bounded():
    """Exact count/mean/min/max over everything; median/p99 over a fixed ring of recent errors."""
    p = PeriodStats(0.001, window=1000)
    for n in range(50_000):
        e = 0.010 if n == 7 else (0.0001 if n < 40_000 else 0.0002)
        p.record(due=n * 0.001, start=n * 0.001 + e, end=n * 0.001 + e)
    s = p.summary()["period_error_ms"]
    assert s["n"] == 50_000 and s["window"] == 1000
    assert s["max"] == pytest.approx(10.0) and s["min"] == pytest.approx(0.1)
    assert s["mean"] == pytest.approx((40_000 * 0.1 + 10_000 * 0.2 + 9.9) / 50_000)
    assert s["median"] == pytest.approx(0.2) and s["p99"] == pytest.approx(0.2)  # the last 1000 only
    assert len(p.errors) == 1000 and p.errors[-1] == pytest.approx(0.0002) and p.errors[0] == pytest.approx(0.0002)
    assert p._ring.nbytes == 8000


@pytest.mark.parametrize("step", [2.5, -2.5])
def test_wall_clock_step_changes_nothing_in_the_ticks(step: float):
    """The epoch is given on the wall clock and converted once; a +-2.5 s wall step mid-run neither
    bursts (no tick closer than Ts/2 to the previous) nor stalls, and is reported as an event."""
    mono = FakeClock(5000.0)
    wall = SteppedWall(mono, 1.7e9)
    epoch_wall = wall() + 0.5
    tick = Ticker(epoch_wall, 0.05, clock=mono, sleep=mono.sleep, wall=wall)
    assert tick.epoch == pytest.approx(5000.5)
    starts = []
    for n in range(120):
        if n == 60:
            wall.offset += step
        starts.append(tick.wait(n))
        mono.t += 0.002
        tick.done()
    gaps = [b - a for a, b in itertools.pairwise(starts)]
    assert min(gaps) > 0.025 and max(gaps) < 0.051
    assert tick.stats.missed == 0 and tick.stats.summary()["period_error_ms"]["max"] < 1.0
    (ev,) = tick.drain_events()
    assert ev["kind"] == "wall_clock_step" and ev["tick"] == 60 and ev["step_s"] == pytest.approx(step)
    assert tick.wall_steps == 1 and tick.drain_events() == []


def test_wall_watch_ignores_slewing_and_reports_steps():
    w = WallWatch(threshold_s=0.005, max_rate=1e-3)
    assert w.observe(1000.0, 0.0) is None
    # 500 ppm slew for 10 s: 5 ms of drift, under threshold + rate allowance
    assert w.observe(1010.005, 10.0) is None
    assert w.observe(1012.507, 10.001) == pytest.approx(2.501)
    assert w.steps == 1


def test_realtime_description_when_refused():
    r = {"requested": True, "sched": "SCHED_OTHER", "priority": None, "mlockall": False,
         "errors": {"sched": "EPERM: needs root", "mlockall": "ENOMEM: memlock limit 8192 KiB too small"}}
    line = describe_realtime(r)
    assert "\n" not in line and "SCHED_FIFO refused (EPERM" in line and "mlockall refused (ENOMEM" in line
    assert describe_realtime({"requested": False}).startswith("realtime: not requested")


REALTIME_CHILD = """
import json, os, resource, sys, threading
from teleop.shared.runtime.rt import request_realtime
r = request_realtime(int(sys.argv[1]), threads=sys.argv[2])
others = [int(t) for t in os.listdir("/proc/self/task") if int(t) != threading.get_native_id()]
pol = os.sched_getscheduler(0)
base = pol & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
got = {}
def child():
    got["thread_policy"] = os.sched_getscheduler(0)
t = threading.Thread(target=child); t.start(); t.join()
status = open("/proc/self/status").read()
locked = [ln for ln in status.splitlines() if ln.startswith(("VmLck", "VmRSS"))]
print(json.dumps({"r": r, "policy": base, "is_fifo": base == os.SCHED_FIFO,
                  "priority": os.sched_getparam(0).sched_priority, "thread_policy": got["thread_policy"],
                  "existing_threads": sorted({os.sched_getscheduler(t) for t in others}), "existing": others,
                  "status": locked}))
"""


@pytest.mark.parametrize("threads", ["process", "caller"])
def test_request_realtime_is_honest_in_a_child_process(threads: str):
    """Whatever request_realtime says it got is what the kernel reports afterwards (as root here:
    SCHED_FIFO and mlockall succeed; unprivileged: both refused with the reason). threads="process":
    the threads already there (numpy's, if any) and those started afterwards are SCHED_FIFO too;
    "caller": threads started afterwards run SCHED_OTHER (SCHED_RESET_ON_FORK)."""
    p = subprocess.run([sys.executable, "-c", REALTIME_CHILD, "12", threads], capture_output=True, text=True,
                       timeout=60, check=True)
    out = json.loads(p.stdout)
    r = out["r"]
    print(f"\n{r['description']}; kernel: policy {out['policy']} priority {out['priority']}, "
          f"thread started after: policy {out['thread_policy']}, other threads {out['existing_threads']}; "
          f"{out['status']}")
    assert r["requested"] and "\n" not in r["description"] and r["threads"] == threads
    assert out["is_fifo"] == (r["sched"] == "SCHED_FIFO")
    if r["sched"] == "SCHED_FIFO":
        assert out["priority"] == r["priority"] == 12
        if threads == "process":
            assert out["thread_policy"] == os.SCHED_FIFO
            assert out["existing_threads"] in ([], [os.SCHED_FIFO])
            assert r["threads_set"] == 1 + len(out["existing"])
        else:
            assert out["thread_policy"] == os.SCHED_OTHER
    else:
        assert "sched" in r["errors"]
    vmlck = next(int(ln.split()[1]) for ln in out["status"] if ln.startswith("VmLck"))
    assert (vmlck > 0) == r["mlockall"]
    if os.geteuid() == 0:
        assert r["sched"] == "SCHED_FIFO" and r["mlockall"]
        assert r["mlock_flags"] == "MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT"


def test_request_realtime_never_raises_unprivileged():
    """Without CAP_SYS_NICE / CAP_IPC_LOCK, rtprio limit 0 and a 64 KiB memlock limit (what an
    ordinary user gets): both refused with the reason, no exception."""
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        r = request_realtime()
        assert r["requested"] and "\n" not in r["description"]
        return
    code = "import json; from teleop.shared.runtime.rt import request_realtime; print(json.dumps(request_realtime()))"
    p = subprocess.run(["setpriv", "--inh-caps=-all", "--bounding-set=-all", "--", "sh", "-c",
                        'ulimit -r 0; ulimit -l 64; exec "$0" -c "$1"', sys.executable, code],
                       capture_output=True, text=True, timeout=60, check=True)
    r = json.loads(p.stdout)
    print(f"\nwithout capabilities: {r['description']}")
    assert r["sched"] == "SCHED_OTHER" and r["errors"]["sched"].startswith("EPERM")
    assert not r["mlockall"] and r["errors"]["mlockall"].startswith("ENOMEM")


# ---- CPU affinity (--cpus, teleop run --pin) ---------------------------------------------------------
@pytest.mark.parametrize("text,allowed,want", [
    ("1", {0, 1}, {1}), ("0,1", {0, 1}, {0, 1}), ("2-3", {0, 1, 2, 3}, {2, 3}), (" 0, 2-3 ", {0, 1, 2, 3}, {0, 2, 3}),
])
def test_parse_cpus(text, allowed, want):
    from teleop.shared.runtime.rt import parse_cpus

    assert parse_cpus(text, allowed) == frozenset(want)


@pytest.mark.parametrize("text,msg", [
    ("x", r"'x' is not a CPU list: write e.g. 1, 0,2 or 2-3 \(this process may use 0,1\)"),
    ("", "is not a CPU list"),
    ("3-1", r"'3-1' is not a range of CPU numbers"),
    ("-1", "is not a CPU list"),
    ("2", r"CPU 2 not available to this process; it may use 0,1"),
    ("0-3", r"CPU 2,3 not available"),
])
def test_parse_cpus_refuses_with_what_to_change(text, msg):
    from teleop.shared.runtime.rt import parse_cpus

    with pytest.raises(ValueError, match=msg):
        parse_cpus(text, {0, 1})


PIN_CHILD = r"""
import json, os, sys, threading
from teleop.shared.runtime.rt import pin_process
ev = threading.Event()
t = threading.Thread(target=ev.wait, daemon=True)
t.start()                       # a thread that exists before the pinning
cpu = int(sys.argv[1])
r = pin_process(frozenset({cpu}))
late = {}
def body():
    late["cpus"] = sorted(os.sched_getaffinity(0))
t2 = threading.Thread(target=body)
t2.start(); t2.join()          # a thread started afterwards
tasks = {int(x): sorted(os.sched_getaffinity(int(x))) for x in os.listdir("/proc/self/task")}
print(json.dumps({"r": r, "late": late["cpus"], "tasks": list(tasks.values())}))
"""


def test_pin_process_pins_every_thread_and_those_started_later():
    """What pin_process says is what the kernel reports for every thread of the process, the ones that
    were there before and one started afterwards."""
    cpu = max(os.sched_getaffinity(0))
    p = subprocess.run([sys.executable, "-c", PIN_CHILD, str(cpu)], capture_output=True, text=True, timeout=60,
                       check=True)
    out = json.loads(p.stdout)
    assert out["r"]["cpus"] == [cpu] and "error" not in out["r"]
    assert out["r"]["threads_pinned"] >= 2  # the main thread and the waiting one
    assert out["late"] == [cpu]
    assert all(t == [cpu] for t in out["tasks"]), out["tasks"]


def test_cpus_option_on_a_role_pins_it_and_says_so(capsys):
    """--cpus of the role commands: pinned (in this process, then restored), one line says so, the
    result's real-time record carries it; without --realtime the scheduling is not touched."""
    import argparse

    from teleop.shared.runtime.rt import add_rt_args, realtime_from_args

    p = argparse.ArgumentParser()
    add_rt_args(p)
    before = os.sched_getaffinity(0)
    cpu = max(before)
    try:
        r = realtime_from_args(p.parse_args(["--cpus", str(cpu)]), "slave")
        assert os.sched_getaffinity(0) == {cpu}
    finally:
        os.sched_setaffinity(0, before)
    assert r["requested"] is False and r["cpus"]["cpus"] == [cpu]
    line = capsys.readouterr().err.strip()
    assert line.startswith("teleop slave: realtime: not requested") and f"pinned to CPU {cpu} (" in line
    assert realtime_from_args(p.parse_args([]), "slave") == {"requested": False}
    with pytest.raises(SystemExit):
        p.parse_args(["--cpus", str(max(before) + 64)])
    assert "not available to this process" in capsys.readouterr().err


def test_pin_auto_plans_a_core_each_for_operator_and_slave_at_1_khz():
    from teleop.shared.commands.orchestrate import plan_cpus

    assert plan_cpus("auto", True, 0.001, {0, 1}) == {"operator": [0], "slave": [1]}  # the channel free
    assert plan_cpus("auto", True, 0.001, {2, 3, 5}) == {"operator": [2], "slave": [3], "channel": [5]}
    assert plan_cpus("auto", True, 0.001, set(range(8))) == {"operator": [0], "slave": [1], "channel": [2]}
    assert plan_cpus("auto", True, 0.05, {0, 1}) == {}    # 20 Hz: as before
    assert plan_cpus("auto", False, 0.001, {0, 1}) == {}  # only with --realtime
    assert plan_cpus("auto", True, 0.001, {0}) == {}      # one CPU: nothing to share out
    assert plan_cpus("none", True, 0.001, {0, 1, 2}) == {}


def test_coincident_stalls_are_the_ticks_both_loops_started_late_together() -> None:
    """metrics.coincident_stalls: a stall of one loop alone is not the machine's; one of both is, and
    the catch-up ticks after it (lateness falling by one period a tick) belong to the same event."""
    import numpy as np
    from teleop.shared.core.metrics import coincident_stalls

    Ts = 0.001
    a, b = np.full(1000, 0.05), np.full(1000, 0.05)
    a[100:110] = 9.0  # the operator alone: its own business
    b[300] = 40.0  # the slave alone
    ramp = np.array([21.0, 20.0, 19.0, 18.0, 4.0])  # both stopped ~21 ms, then catching up
    a[500:505], b[500:505] = ramp, ramp + 1.0
    a[800], b[800] = 6.0, 5.0  # exactly at the threshold for the later one
    a[900], b[900] = np.nan, 30.0  # a tick one loop did not record
    s = coincident_stalls(a, b, Ts)
    assert s["n"] == 2 and s["threshold_ms"] == 5.0
    assert s["events"] == [{"tick": 500, "t_s": 0.5, "ticks": 4, "ms": 21.0},
                           {"tick": 800, "t_s": 0.8, "ticks": 1, "ms": 5.0}]
    assert s["max_ms"] == 21.0
    assert coincident_stalls(a, b, Ts, threshold_ms=25.0)["n"] == 0
    assert coincident_stalls(a, b[:600], Ts)["n"] == 1  # the shorter trace bounds the comparison
    assert len(coincident_stalls(np.full(100, 9.0) * (np.arange(100) % 2), np.full(100, 9.0), Ts, keep=3)["events"]) == 3
    empty = coincident_stalls(np.array([]), np.array([]), Ts)
    assert empty["n"] == 0 and empty["events"] == [] and empty["max_ms"] is None
