"""Real-time loop timing: absolute deadlines on CLOCK_MONOTONIC (no drift, immune to wall-clock
steps), period error and missed deadlines with bounded memory, wall-clock step detection, and the
`--realtime` request (SCHED_FIFO + mlockall).

`PeriodStats` and `WallWatch` are pure (timestamps in, statistics / steps out); `Ticker` adds the
clocks and the sleep. docs/liveness-and-clocks.md.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import errno
import gc
import math
import os
import resource
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, overload

import numpy as np

from ..core.playout import DEFERRED_WINDOW, defer_quantiles, ring_tail

RECENT_WINDOW = 100_000  # period errors kept for the median and p99 (100 s at 1 kHz, 83 min at 20 Hz)


class _Recent(Sequence[float]):
    """Read-only view of a ring, oldest first, without copying (so `errors[-1]` is O(1))."""

    def __init__(self, ring: np.ndarray, n: int, head: int):
        self._ring, self._n, self._head = ring, n, head

    def __len__(self) -> int:
        return min(self._n, self._ring.size)

    @overload
    def __getitem__(self, i: int) -> float: ...
    @overload
    def __getitem__(self, i: slice) -> list[float]: ...
    def __getitem__(self, i: int | slice) -> float | list[float]:
        size = len(self)
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(size))]
        if i < 0:
            i += size
        if not 0 <= i < size:
            raise IndexError("period error index out of range (only the most recent are kept)")
        start = 0 if self._n <= self._ring.size else self._head
        return float(self._ring[(start + i) % self._ring.size])

    def __iter__(self) -> Iterator[float]:
        return (self[i] for i in range(len(self)))


class PeriodStats:
    """Tick n is due at epoch + n Ts. Period error = actual start - due time (>= 0 when sleeping);
    a deadline is missed when the work of tick n ends after tick n+1 is due.

    Memory is bounded: count, mean, min and max are exact over the whole run; median and p99 are
    over the `window` most recent errors (a fixed ring), which `summary()` states as `window`."""

    def __init__(self, Ts: float, window: int = RECENT_WINDOW):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.Ts = Ts
        self.missed = 0
        self.ticks = 0
        self.last_error = math.nan  # start - due of the latest tick (s)
        self._ring = np.empty(int(window))
        self._head = 0
        self._sum = 0.0
        self._min = math.inf
        self._max = -math.inf

    @property
    def window(self) -> int:
        return self._ring.size

    @property
    def errors(self) -> Sequence[float]:
        """The most recent period errors (s), oldest first; `errors[-1]` is `last_error`."""
        return _Recent(self._ring, self.ticks, self._head)

    def record(self, due: float, start: float, end: float) -> None:
        e = start - due
        self.ticks += 1
        self.last_error = e
        self._sum += e
        self._min = min(self._min, e)
        self._max = max(self._max, e)
        self._ring[self._head] = e
        self._head = (self._head + 1) % self._ring.size
        if end > due + self.Ts:
            self.missed += 1

    def summary(self, defer: bool = False) -> dict:
        """defer: median and p99 left to playout.resolve_quantiles (as Stats.summary)."""
        n = self.ticks
        if n == 0:
            s: dict[str, Any] = {"n": 0, "mean": None, "min": None, "median": None, "p99": None, "max": None}
        else:
            recent = ring_tail(self._ring, self._head, n, DEFERRED_WINDOW if defer else None) * 1e3
            s = defer_quantiles({"n": n, "mean": self._sum / n * 1e3, "min": self._min * 1e3, "median": None,
                                 "p99": None, "max": self._max * 1e3}, recent, defer)
        s["window"] = min(self.window, DEFERRED_WINDOW) if defer else self.window  # median, p99: the most recent
        return {"ticks": n, "missed_deadlines": self.missed, "period_error_ms": s, "clock": "monotonic"}


_NEVER = threading.Event()


def prepare_loop(Ts: float) -> float:
    """Just before a control loop of period Ts; returns the GIL switch interval set (s).

    * Collect once, then freeze every object alive (the imported modules, the DGPC design, the
      sessions) out of the cyclic collector's reach. Without it a full (generation 2) collection
      walks ~70 000 start-up objects: 10-30 ms with the GIL held, tens of missed 1 ms deadlines and a
      burst of late samples whenever it comes. After it, a collection walks what the run allocated.
    * The GIL switch interval becomes Ts / 10 (between 0.1 ms and CPython's default 5 ms). A thread
      that wakes up waits for the GIL until its holder blocks or this interval forces a hand-over: at
      the default, a waking loop thread waited up to 5 ms behind the checkpoint writer's JSON and npz
      (a burst of late samples every second at 1 kHz). At 20 Hz it stays 5 ms."""
    gc.collect()
    gc.freeze()
    interval = min(max(Ts / 10, 1e-4), 5e-3)
    sys.setswitchinterval(interval)
    return interval


class GcPauses:
    """The cyclic collector's pauses in this process (a `gc.callbacks` entry): per generation the
    count, total and max (ms), and the latest `KEEP` pauses of `LONG_S` or more with the time they
    ended (`stamp`), so that a stall of a loop can be told apart from a collection (or pinned on one).
    Collections run in whichever thread allocates, with the GIL held: every thread waits for them."""

    LONG_S = 0.001
    KEEP = 32

    def __init__(self, clock: Callable[[], float] = time.monotonic,
                 stamp: Callable[[], float] | None = None) -> None:
        """clock times the pauses (monotonic: a wall-clock step cannot fake one); stamp (default:
        clock) gives the time recorded with a long pause, e.g. time.time for a process whose epoch
        is a wall-clock instant."""
        self.clock = clock
        self.stamp = clock if stamp is None else stamp
        self._t0 = math.nan
        self.n = [0, 0, 0]
        self.total_s = [0.0, 0.0, 0.0]
        self.max_s = [0.0, 0.0, 0.0]
        self.long: list[tuple[float, int, float, int]] = []  # (stamp at the end, generation, s, collected)

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        now = self.clock()
        if phase == "start":
            self._t0 = now
            return
        dt, g = now - self._t0, info["generation"]
        if math.isnan(dt):
            return  # installed between a collection's start and stop
        self.n[g] += 1
        self.total_s[g] += dt
        self.max_s[g] = max(self.max_s[g], dt)
        if dt >= self.LONG_S:
            at = now if self.stamp is self.clock else self.stamp()
            self.long = [*self.long[-(self.KEEP - 1):], (at, g, dt, info.get("collected", 0))]

    def install(self) -> GcPauses:
        if self not in gc.callbacks:
            gc.callbacks.append(self)
        return self

    def remove(self) -> None:
        if self in gc.callbacks:
            gc.callbacks.remove(self)

    def summary(self, epoch: float | None = None) -> dict[str, Any]:
        """`long` times are seconds after `epoch` (the loop's tick 0 on the same clock), if given."""
        t0 = 0.0 if epoch is None else epoch
        return {"collections": list(self.n), "total_ms": [round(t * 1e3, 3) for t in self.total_s],
                "max_ms": [round(t * 1e3, 3) for t in self.max_s], "long_ms": self.LONG_S * 1e3,
                "long": [{"t_s": round(t - t0, 4), "generation": g, "ms": round(dt * 1e3, 3), "collected": c}
                         for t, g, dt, c in self.long],
                "t_from": "epoch" if epoch is not None else "monotonic"}


def sleep(seconds: float) -> None:
    """time.sleep through a timed wait: libfaketime 0.9.10 breaks Python's clock_nanosleep when it
    fakes only CLOCK_REALTIME (FAKETIME_DONT_FAKE_MONOTONIC=1, the mode our skewed-clock tests use).
    The timed wait itself runs on CLOCK_MONOTONIC, so a wall-clock step does not shorten or stretch it."""
    if seconds > 0:
        _NEVER.wait(seconds)
    else:
        os.sched_yield()  # a spin turn that lets a subscriber callback take the GIL (Ticker.wait)


def wall_minus_monotonic(wall: Callable[[], float] = time.time,
                         mono: Callable[[], float] = time.monotonic, tries: int = 3) -> tuple[float, float]:
    """(wall - monotonic, uncertainty) from the tightest of `tries` mono/wall/mono readings."""
    best = (0.0, math.inf)
    for _ in range(tries):
        m0 = mono()
        w = wall()
        m1 = mono()
        if m1 - m0 < best[1]:
            best = (w - (m0 + m1) / 2.0, m1 - m0)
    return best


def _fifo_now() -> bool:
    """The calling thread runs SCHED_FIFO or SCHED_RR (what --realtime asks for)."""
    try:
        return os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except (AttributeError, OSError):
        return False


class WallWatch:
    """Detects steps of the wall clock against the monotonic clock (pure: readings in, steps out).

    `observe(wall, mono)` returns the step (s) when wall - mono moved by more than
    `threshold_s + max_rate * elapsed` since the previous observation (slewing NTP moves it by at
    most 500 ppm), else None. Pass readings taken together (`wall_minus_monotonic`)."""

    def __init__(self, threshold_s: float = 0.005, max_rate: float = 1e-3):
        self.threshold_s = threshold_s
        self.max_rate = max_rate
        self._diff: float | None = None
        self._mono: float | None = None
        self.steps = 0
        self.last_step_s = 0.0

    def observe(self, wall: float, mono: float) -> float | None:
        diff = wall - mono
        prev, prev_mono = self._diff, self._mono
        self._diff, self._mono = diff, mono
        if prev is None or prev_mono is None:
            return None
        step = diff - prev
        if abs(step) > self.threshold_s + self.max_rate * abs(mono - prev_mono):
            self.steps += 1
            self.last_step_s = step
            return step
        return None


class SenderToMonotonic:
    """The map from a peer's wall clock to this process's monotonic clock, for scheduling on the
    monotonic clock what a peer stamped with its wall clock (pure: readings in, offset out).

    q = local monotonic - sender wall = o - d, from the clock tracker's o = local wall - sender wall
    and d = local wall - local monotonic (`wall_minus_monotonic`). A step of the local wall clock moves
    d at once but o only when the tracker re-bases (about 0.25 s later): in between q would be off by
    the whole step. So when d moved by more than `threshold_s` since the last accepted reading and q
    disagrees with the last accepted q by more than `threshold_s`, the last q is held (`holds` counts
    the episodes) until the tracker's re-based o agrees again, or at most `hold_max_s`. A step of the
    sender's clock does not move d: the new q is taken as soon as the tracker has it."""

    def __init__(self, threshold_s: float = 0.005, hold_max_s: float = 5.0):
        self.threshold_s = threshold_s
        self.hold_max_s = hold_max_s
        self.q: float | None = None
        self._d = 0.0
        self._held_since: float | None = None
        self.holds = 0
        self.held_too_long = 0

    def update(self, o: float, d: float, mono: float) -> float:
        q = o - d
        if self.q is None or abs(q - self.q) <= self.threshold_s or abs(d - self._d) <= self.threshold_s:
            self.q, self._d, self._held_since = q, d, None
            return q
        if self._held_since is None:
            self._held_since = mono
            self.holds += 1
        elif mono - self._held_since > self.hold_max_s:
            self.held_too_long += 1
            self.q, self._d, self._held_since = q, d, None
        return self.q


class Ticker:
    """Absolute deadlines on the monotonic clock.

    `epoch` is a wall-clock instant (time.time, as the start message carries it). It is converted
    ONCE, here, to the monotonic clock; from then on the ticker waits and measures on `clock`
    (time.monotonic) only, so a step of the wall clock causes neither a burst of ticks nor a stall.
    The wall clock is read once per tick (in `wait`) to notice such a step: `drain_events()` returns
    `{"t_wall", "kind": "wall_clock_step", "step_s", "tick"}` for each one.

    Tests pass a simulated `clock`; without `wall` the epoch is then taken on that clock."""

    SPIN_S = 0.0003  # spin (yielding) only this long before each deadline; sleep before that
    # under SCHED_FIFO/RR a timed wait overshoots 19 us median, 42 us p99, 71 us p99.9 here (70 / 91 /
    # 216 us without): a shorter spin, 10 % of a 1 kHz period instead of 30 %
    SPIN_RT_S = 0.0001

    def __init__(self, epoch: float, Ts: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = sleep, wall: Callable[[], float] | None = None,
                 watch_wall: bool = True):
        if wall is None:  # a simulated clock without a wall clock: the epoch is on that clock
            wall = time.time if clock is time.monotonic else clock
        self.Ts, self.clock, self.wall, self._sleep = Ts, clock, wall, sleep
        self.spin_s = self.SPIN_RT_S if clock is time.monotonic and _fifo_now() else self.SPIN_S
        self.epoch_wall = epoch
        diff, self.epoch_uncertainty_s = wall_minus_monotonic(wall, clock)
        self.epoch = epoch - diff  # on `clock`
        self.stats = PeriodStats(Ts)
        self._due = self.epoch
        self._start = self.epoch
        self._watch = WallWatch() if watch_wall else None
        if self._watch is not None:
            m = clock()
            self._watch.observe(diff + m, m)
        self._events: list[dict] = []
        self._n = 0
        self.between = threading.Event()  # set while the loop waits for its next tick (see gate)

    def due(self, n: int) -> float:
        """Due time of tick n on the monotonic clock."""
        return self.epoch + n * self.Ts

    def wait(self, n: int) -> float:
        """Sleep until tick n is due; returns the actual start time (monotonic)."""
        self._n = n
        self._due = self.epoch + n * self.Ts
        self.between.set()
        while True:
            remaining = self._due - self.clock()
            if remaining <= 0:
                break
            # sleep until SPIN_S before the deadline, then spin (a timed wait overshoots by ~0.07 ms
            # median, 0.13 ms p99 here); sleep(0) yields the GIL on every turn: a spin that kept it
            # would hold a subscriber callback (a sample arriving just before its tick) for up to the
            # spin's length, which at Ts = 1 ms makes samples late. Spinning only the last SPIN_S
            # keeps a 1 kHz loop off a whole core (it spun whenever < 2 ms remained, i.e. always).
            self._sleep(remaining - self.spin_s if remaining > self.spin_s + 0.0001 else 0.0)
        self.between.clear()
        self._start = self.clock()
        if self._watch is not None:
            self._check_wall()
        return self._start

    GATE_S = 0.0004  # room a background piece of work needs before the next tick

    def gate(self, need_s: float = GATE_S, give_up_s: float = 0.1) -> None:
        """For another thread of the loop's process: return when the loop is between ticks with at
        least need_s before the next one, so that a short piece of work (well under need_s) done
        then never makes the loop wait for the GIL. After give_up_s without such a moment (a loop
        that never waits, a stopped loop) it returns anyway."""
        end = self.clock() + give_up_s
        while self.clock() < end:
            if not self.between.wait(max(end - self.clock(), 0.0)):
                return
            room = self._due - self.clock()
            if room >= need_s and self.between.is_set():
                return
            self._sleep(max(room, 0.0) + 5e-5)  # past this tick's start: wait for the next gap

    def done(self) -> float:
        end = self.clock()
        self.stats.record(self._due, self._start, end)
        return end

    def _check_wall(self) -> None:
        m0 = self.clock()
        w = self.wall()
        m1 = self.clock()
        if m1 - m0 > 0.001:  # preempted between the readings: no verdict this tick
            return
        assert self._watch is not None
        step = self._watch.observe(w, (m0 + m1) / 2.0)
        if step is not None:
            self._events.append({"t_wall": w, "kind": "wall_clock_step", "step_s": step, "tick": self._n})

    @property
    def wall_steps(self) -> int:
        return self._watch.steps if self._watch is not None else 0

    def drain_events(self) -> list[dict]:
        ev, self._events = self._events, []
        return ev


# ---------------------------------------------------------------------------------------- --realtime
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4
_CAP_IPC_LOCK = 14


def _mlockall(flags: int) -> int:
    """0 or the errno of mlockall(flags)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    if libc.mlockall(ctypes.c_int(flags)) == 0:
        return 0
    return ctypes.get_errno() or errno.EPERM


def request_realtime(priority: int = 10, lock_memory: bool = True, threads: str = "process") -> dict:
    """Ask for SCHED_FIFO at `priority` and mlockall. Never raises; returns what it got.

    threads="process" (default): every thread of the process now (Zenoh's, Rerun's) and every one
    created later (inherited). With CPython this is the one that works: any thread may hold the GIL
    the loop needs next, and a SCHED_OTHER thread holding it while the machine is loaded stalls a
    SCHED_FIFO loop as surely as its own preemption would (priority inversion; measured in
    tests/test_clockstep.py's load, docs/liveness-and-clocks.md). Processes spawned afterwards
    inherit it too. threads="caller": the calling thread only, SCHED_FIFO | SCHED_RESET_ON_FORK (threads
    and processes it creates start SCHED_OTHER).
    mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) when the process may lock without limit
    (CAP_IPC_LOCK, e.g. root, or RLIMIT_MEMLOCK unlimited), else MCL_CURRENT | MCL_ONFAULT only, so
    that later allocations cannot fail on the lock limit. MCL_ONFAULT locks pages as they are touched
    instead of populating every mapping at once: without it, each thread stack, malloc arena and
    Rerun buffer mapped afterwards is faulted in whole when mapped (measured: 1-2 s stalls of the
    first ticks, and a channel that missed the start). Node calls it at the end of __init__ when
    --realtime is given.

    Returns e.g. {"requested": True, "sched": "SCHED_FIFO", "priority": 10, "threads": "process",
    "threads_set": 14, "mlockall": True, "mlock_flags": "MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT", "errors": {},
    "description": "realtime: ..."}."""
    if threads not in ("process", "caller"):
        raise ValueError(f"threads must be 'process' or 'caller', got {threads!r}")
    out: dict[str, Any] = {"requested": True, "sched": None, "priority": None, "threads": threads,
                           "threads_set": 0, "mlockall": False, "mlock_flags": None, "errors": {}}
    _set_fifo(out, priority, threads)
    if lock_memory:
        _lock_memory(out)
    out["description"] = describe_realtime(out)
    return out


def lower_this_thread() -> int | None:
    """A background thread of a --realtime process (the checkpoint writer): one SCHED_FIFO
    priority below the control path, so that any control thread of any of our processes preempts
    it: at the same priority its 5-6 ms of CPU per checkpoint at 1 kHz competes with the channel's
    forwarding for a core (reasoning; in 10 s lan-1khz runs the effect was within the run-to-run
    noise). Call once per thread: each call lowers by one more. Returns the priority set, or None
    (not SCHED_FIFO/RR, or already at the lowest)."""
    try:
        policy = os.sched_getscheduler(0)
        if policy not in (os.SCHED_FIFO, os.SCHED_RR):
            return None
        prio = os.sched_getparam(0).sched_priority
        if prio <= os.sched_get_priority_min(policy):
            return None
        os.sched_setscheduler(0, policy, os.sched_param(prio - 1))
        return prio - 1
    except (OSError, AttributeError):
        return None


def _set_fifo(out: dict[str, Any], priority: int, threads: str) -> None:
    """SCHED_FIFO at priority (clamped) for the caller or every thread; into out (sched, priority,
    threads_set, threads_failed, errors["sched"])."""
    try:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        prio = min(max(int(priority), lo), hi)
        param = os.sched_param(prio)
        if threads == "caller":
            os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0), param)
            out["threads_set"] = 1
        else:
            os.sched_setscheduler(0, os.SCHED_FIFO, param)  # the caller first: fails fast when refused
            n, failed = 1, 0
            me = threading.get_native_id()
            for tid in _task_ids():
                if tid == me:
                    continue
                try:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, param)
                    n += 1
                except OSError:  # a thread that just ended
                    failed += 1
            out["threads_set"] = n
            if failed:
                out["threads_failed"] = failed
        out["sched"], out["priority"] = "SCHED_FIFO", prio
    except (OSError, AttributeError, ValueError) as e:
        out["errors"]["sched"] = _why(e, "SCHED_FIFO")
        out["sched"] = _policy_name()


def _lock_memory(out: dict[str, Any]) -> None:
    """mlockall with MCL_FUTURE only when unlimited, MCL_ONFAULT when the kernel has it; into out
    (mlockall, mlock_flags, errors["mlockall"])."""
    try:
        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        unlimited = _has_capability(_CAP_IPC_LOCK) or soft == resource.RLIM_INFINITY
        flags = _MCL_CURRENT | _MCL_FUTURE if unlimited else _MCL_CURRENT
        err = _mlockall(flags | _MCL_ONFAULT)
        if err == errno.EINVAL:  # a kernel before 4.4: no MCL_ONFAULT
            err = _mlockall(flags)
        else:
            flags |= _MCL_ONFAULT
        if err == 0:
            out["mlockall"] = True
            out["mlock_flags"] = "|".join(n for b, n in ((_MCL_CURRENT, "MCL_CURRENT"), (_MCL_FUTURE, "MCL_FUTURE"),
                                                          (_MCL_ONFAULT, "MCL_ONFAULT")) if flags & b)
        else:
            out["errors"]["mlockall"] = _why(OSError(err, os.strerror(err)), "mlockall", soft)
    except (OSError, AttributeError, ValueError) as e:
        out["errors"]["mlockall"] = _why(e, "mlockall")


def _task_ids() -> list[int]:
    try:
        return sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return [threading.get_native_id()]


def _has_capability(bit: int) -> bool:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> bit & 1)
    except (OSError, ValueError):
        pass
    return os.geteuid() == 0


def _policy_name() -> str:
    try:
        p = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    except OSError:
        return "unknown"
    names = {getattr(os, k): k for k in ("SCHED_OTHER", "SCHED_BATCH", "SCHED_IDLE", "SCHED_FIFO", "SCHED_RR")
             if hasattr(os, k)}
    return names.get(p, str(p))


def _why(e: BaseException, what: str, memlock: int | None = None) -> str:
    if isinstance(e, OSError) and e.errno == errno.EPERM:
        hint = ("needs root, CAP_SYS_NICE or an rtprio limit (ulimit -r / LimitRTPRIO=)" if what == "SCHED_FIFO"
                else "needs CAP_IPC_LOCK or a larger memlock limit (ulimit -l / LimitMEMLOCK=)")
        return f"EPERM: {hint}"
    if isinstance(e, OSError) and e.errno == errno.ENOMEM and what == "mlockall":
        lim = "unlimited" if memlock in (None, resource.RLIM_INFINITY) else f"{memlock // 1024} KiB"
        return f"ENOMEM: memlock limit {lim} too small (ulimit -l / LimitMEMLOCK=infinity)"
    if isinstance(e, OSError) and e.errno is not None:
        return f"{errno.errorcode.get(e.errno, e.errno)}: {e.strerror}"
    return f"{type(e).__name__}: {e}"


def describe_realtime(r: dict) -> str:
    """One line for the process's output."""
    if not r.get("requested"):
        return "realtime: not requested (SCHED_OTHER, memory not locked)"
    parts = []
    if "sched" in r.get("errors", {}):
        parts.append(f"SCHED_FIFO refused ({r['errors']['sched']}), running {r.get('sched')}")
    else:
        who = ("this thread only" if r.get("threads") == "caller"
               else f"all {r.get('threads_set')} threads and those started later")
        parts.append(f"SCHED_FIFO priority {r.get('priority')} ({who})")
    if r.get("mlockall"):
        parts.append(f"memory locked ({r.get('mlock_flags')})")
    elif "mlockall" in r.get("errors", {}):
        parts.append(f"mlockall refused ({r['errors']['mlockall']})")
    else:
        parts.append("memory not locked")
    return "realtime: " + "; ".join(parts)


# ------------------------------------------------------------------------------------ CPU affinity
def parse_cpus(text: str, allowed: set[int] | None = None) -> frozenset[int]:
    """'1', '0,2', '2-3', '0,2-3' -> the CPU numbers; ValueError saying what to change. allowed: the
    CPUs this process may use (default: its affinity now); a CPU outside it is refused."""
    if allowed is None:
        allowed = set(os.sched_getaffinity(0))
    have = _cpu_list(allowed)
    cpus: set[int] = set()
    for part in str(text).split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if sep else int(a)
        except ValueError:
            raise ValueError(f"{text!r} is not a CPU list: write e.g. 1, 0,2 or 2-3 (this process may use {have})"
                             ) from None
        if lo < 0 or hi < lo:
            raise ValueError(f"{text!r}: {part.strip()!r} is not a range of CPU numbers (e.g. 2-3)")
        cpus.update(range(lo, hi + 1))
    outside = sorted(cpus - set(allowed))
    if outside:
        raise ValueError(f"{text!r}: CPU {_cpu_list(set(outside))} not available to this process; it may use {have}")
    return frozenset(cpus)


def _cpu_list(cpus: set[int] | frozenset[int]) -> str:
    return ",".join(str(c) for c in sorted(cpus))


def pin_process(cpus: frozenset[int] | set[int]) -> dict[str, Any]:
    """Restrict every thread of this process to cpus (threads started later inherit it from the
    thread that starts them). Returns {"cpus": [...], "threads_pinned": n} or with "error".

    Why (docs/one-khz.md, "Margin, pinning and priorities"): at 1 kHz on 2 cores, operator and
    slave pinned to a core each (the channel free) cut the loops' period error p99 from 0.35-0.41 to
    0.20-0.23 ms and the missed deadlines from 24-44 to 1-3 per 10 s. A likely reason, not measured
    on its own: a process's threads then hand the GIL to each other on one core instead of waking
    each other across cores."""
    out: dict[str, Any] = {"cpus": sorted(cpus), "threads_pinned": 0}
    try:
        n = 0
        for tid in _task_ids():
            try:
                os.sched_setaffinity(tid, cpus)
                n += 1
            except ProcessLookupError:  # a thread that just ended
                pass
        out["threads_pinned"] = n
    except (OSError, AttributeError) as e:
        out["error"] = f"{type(e).__name__}: {e}"
    return out


def add_rt_args(p: argparse.ArgumentParser, cpus: bool = True) -> None:
    g = p.add_argument_group("real time")
    g.add_argument("--realtime", action="store_true",
                   help="run the control loop SCHED_FIFO and lock memory (mlockall) where permitted; "
                        "prints one line saying what it got; recorded in the result")
    g.add_argument("--rt-priority", type=int, default=10, metavar="N",
                   help="SCHED_FIFO priority with --realtime (1-99, default 10)")
    g.add_argument("--rt-threads", choices=("process", "caller"), default="process",
                   help="with --realtime: every thread of the process (default; the GIL makes any thread "
                        "the loop's bottleneck) or only the control loop's thread")
    if cpus:
        g.add_argument("--cpus", type=_cpus_arg, default=None, metavar="LIST",
                       help="run every thread of this process on these CPUs (e.g. 1, 0,2 or 2-3): at 1 kHz "
                            "give the operator and the slave a core each (docs/one-khz.md, \"Margin, pinning and priorities\"); "
                            "recorded in the result with the real-time settings")


def _cpus_arg(text: str) -> frozenset[int]:
    try:
        return parse_cpus(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def realtime_from_args(args: argparse.Namespace, role: str = "", out: Callable[[str], Any] | None = None) -> dict:
    """`request_realtime` when `--realtime` was given, `pin_process` when `--cpus` was (printing one
    line), else {"requested": False}; the pinning, if any, is under "cpus"."""
    cpus = getattr(args, "cpus", None)
    if not getattr(args, "realtime", False) and cpus is None:
        return {"requested": False}
    if getattr(args, "realtime", False):
        r = request_realtime(getattr(args, "rt_priority", 10), threads=getattr(args, "rt_threads", "process"))
    else:
        r = {"requested": False}
        r["description"] = describe_realtime(r)
    if cpus is not None:
        r["cpus"] = pin_process(cpus)
        r["description"] += (f"; pinned to CPU {_cpu_list(cpus)} ({r['cpus']['threads_pinned']} threads)"
                             if "error" not in r["cpus"] else f"; pinning refused ({r['cpus']['error']})")
    line = f"teleop {role}: {r['description']}" if role else r["description"]
    if out is None:
        import sys

        print(line, file=sys.stderr, flush=True)
    else:
        out(line)
    return r
