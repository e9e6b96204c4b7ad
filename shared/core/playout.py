"""Step-indexed playout: the FIFO queueing of the paper (section 3) as a mailbox keyed by step k.

The paper assumes constant and equal delays h = d Ts. Every process is step-indexed, so the FIFO
that turns a random network delay into the constant one is a mailbox: the receiver's callback
puts the sample of state k under k, and the consumer's tick n takes k = n - d. A sample is **late**
when it is not there at that tick, and for no other reason: there are no release instants, no
guard and no release thread. Pure module: every time is an explicit argument, no clock, no threads
(the caller serialises push and take, shared/runtime/node.py::PlayoutWorker does it with a lock).

Timeline of the sample of state k (docs/timing.md): created during tick k - 1 and stamped t_send
(sender clock), it arrives at t_arrival (receiver clock), and is consumed at tick k + d. Two numbers
are reconstructed for every sample:

    delay = t_arrival - (t_send + offset)     one-way delay; offset = receiver_clock - sender_clock
    slack = t_tick - t_arrival                how long before its tick it arrived (< 0: late)

For a sample that arrives after its tick, t_tick is the time of the take of its k, kept in a ring
of the `window` most recent takes. Both feed streamed statistics (`Stats`: exact n/mean/min/max,
median and p99 over a ring of the most recent values), so memory stays flat over any run length.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

ACCEPTED = "accepted"  # stored under its k until the take of k
DUPLICATE = "duplicate"  # same k already seen (waiting, taken, or arrived late): the first copy wins
STALE = "stale"  # k already consumed or skipped by the consumer (a late arrival is stale): dropped
OUT_OF_WINDOW = "out_of_window"  # k >= next_k + ahead: refused, not remembered
REJECTED = "rejected"  # mailbox full (capacity < ahead only): refused, not remembered
FUTURE_T_SEND = "future_t_send"  # t_send + offset more than max_future_s after the arrival: refused
OLD_T_SEND = "old_t_send"  # t_send + offset more than max_age_s before the arrival: refused
OUTCOMES = (ACCEPTED, DUPLICATE, STALE, OUT_OF_WINDOW, REJECTED, FUTURE_T_SEND, OLD_T_SEND)
REFUSALS = (OUT_OF_WINDOW, REJECTED, FUTURE_T_SEND, OLD_T_SEND)  # counted, never stored, never mark k seen

WINDOW = 4096  # default memory in steps (ring of consumed k: duplicate vs late, tick time of a late one)
AHEAD_MIN = 64  # steps a genuine sample may run ahead of the consumer beyond d (PlayoutWorker)
AHEAD_S = 1.0  # ... and at least this many seconds of them
MAX_FUTURE_S = 5.0  # t_send may lead the receiver's clock (after the offset) by this much: clock error
MAX_AGE_S = 30.0  # t_send may lag it by h + this much; older is a replay or a clock gone wrong
STATS_WINDOW = 100_000  # values kept for the median and p99 of a streamed statistic

# state of a consumed (taken or skipped) k in the ring of recent ticks
_TAKEN = 0  # taken with its sample
_MISSING = 1  # taken, nothing had arrived (lost so far)
_LATE = 2  # taken, nothing had arrived, a copy arrived afterwards
_SKIPPED = 3  # skipped, nothing arrived (yet)
_SKIPPED_SEEN = 4  # skipped, a copy was there (discarded) or arrived afterwards


class FirstByK:
    """The first value recorded for each step index k, for the `size` most recent steps: a fixed
    ring keyed by k % size (pure, O(1), no allocation after construction).

    Replaces an OrderedDict capped at `size`, whose hash table was rebuilt as it grew: at k = 21 846,
    43 691 and 87 382 one insert took 0.9, 1.8 and 3.7 ms on an idle process, under the channel's
    lock and with the GIL held; in eight of ten 60 s 1 kHz runs a burst of 1-18 samples was late at
    43.7 s (those runs' largest channel forward errors: 10-18 ms). A k older than the one its slot
    holds (a straggler more than `size` steps behind) is not recorded."""

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self._k = np.full(int(size), -1, dtype=np.int64)
        self._v = np.zeros(int(size))

    def put_first(self, k: int, value: float) -> bool:
        """Record value for k unless k already has one (or is older than its slot's); True if recorded."""
        i = k % self._k.size
        held = int(self._k[i])
        if held >= k:  # k itself (a later copy keeps the first value), or a newer step
            return False
        self._k[i] = k
        self._v[i] = value
        return True

    def items(self) -> list[tuple[int, float]]:
        """(k, value) for the recorded steps, by k."""
        m = self._k >= 0
        ks, vs = self._k[m], self._v[m]
        order = np.argsort(ks, kind="stable")
        return list(zip(ks[order].tolist(), vs[order].tolist()))

    def __len__(self) -> int:
        return int(np.count_nonzero(self._k >= 0))


class Stats:
    """Streamed statistic of bounded memory: n, mean, min and max are exact over every value
    added; median and p99 are over the `window` most recent ones (a fixed numpy ring)."""

    __slots__ = ("_i", "_ring", "_sum", "max", "min", "n")

    def __init__(self, window: int = STATS_WINDOW):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._ring = np.empty(int(window))
        self._i = 0
        self.n = 0
        self._sum = 0.0
        self.min = math.inf
        self.max = -math.inf

    @property
    def window(self) -> int:
        return self._ring.size

    def add(self, x: float) -> None:
        self.n += 1
        self._sum += x
        self.min = min(self.min, x)
        self.max = max(self.max, x)
        self._ring[self._i] = x
        self._i = (self._i + 1) % self._ring.size

    def recent(self, last: int | None = None) -> np.ndarray:
        """The most recent values still in the ring (at most `last` of them), oldest first."""
        return ring_tail(self._ring, self._i, self.n, last)

    def summary(self, defer: bool = False) -> dict[str, Any]:
        """Like metrics.summary_stats, plus `window`: median and p99 cover the most recent `window` values.
        defer: leave median and p99 to `resolve_quantiles` (the summary carries a copy of the recent
        values): a control loop's checkpoint takes the copy, another thread does the O(window) work.
        A deferred summary covers at most the DEFERRED_WINDOW most recent values (its `window` says
        so), so that the other thread's work fits between two 1 ms ticks; the final one covers all."""
        if self.n == 0:
            return {"n": 0, "mean": None, "min": None, "median": None, "p99": None, "max": None,
                    "window": self.window}
        window = min(self.window, DEFERRED_WINDOW) if defer else self.window
        out = {"n": self.n, "mean": self._sum / self.n, "min": float(self.min), "median": None, "p99": None,
               "max": float(self.max), "window": window}
        return defer_quantiles(out, self.recent(window), defer)


def ring_tail(ring: np.ndarray, head: int, n: int, last: int | None = None) -> np.ndarray:
    """A copy of the `last` (default: all) most recent of n values written into `ring` in turn,
    `head` being the next slot to write; oldest first."""
    size = ring.size
    if n < size:
        return ring[max(0, n - last) if last is not None else 0: n].copy()
    if last is None or last >= size:
        return np.concatenate([ring[head:], ring[:head]])
    if last <= head:
        return ring[head - last: head].copy()
    return np.concatenate([ring[size - (last - head):], ring[:head]])


DEFERRED_WINDOW = 10_000  # values a deferred (checkpoint) median and p99 cover: ~0.15 ms each
RECENT_KEY = "_recent"  # a deferred summary's copy of its recent values (never written out)


def defer_quantiles(out: dict[str, Any], recent: np.ndarray, defer: bool) -> dict[str, Any]:
    """Fill out's median and p99 from `recent` now, or (defer) park `recent` for resolve_quantiles."""
    out[RECENT_KEY] = recent
    return out if defer else resolve_quantiles(out)


def resolve_quantiles(doc: Any, before: Callable[[], None] | None = None) -> Any:
    """Fill in place every deferred summary in doc (nested dicts and lists): median and p99 of the
    parked recent values, which are removed. `before` is called before each (a writer thread waits there
    for the control loop's idle time). Returns doc."""
    if isinstance(doc, dict):
        r = doc.pop(RECENT_KEY, None)
        if r is not None:
            if before is not None:
                before()
            doc["median"], doc["p99"] = float(np.median(r)), float(np.percentile(r, 99))
        for v in doc.values():
            if isinstance(v, (dict, list)):
                resolve_quantiles(v, before)
    elif isinstance(doc, list):
        for v in doc:
            if isinstance(v, (dict, list)):
                resolve_quantiles(v, before)
    return doc


class Stamped(Protocol):
    @property
    def k(self) -> int: ...

    @property
    def t_send(self) -> float: ...


S = TypeVar("S", bound=Stamped)


@dataclass(frozen=True, slots=True)
class Taken(Generic[S]):
    """What take(k) hands out: the sample and the two reconstructed times."""

    sample: S
    t_arrival: float  # receiver clock
    delay: float  # t_arrival - (t_send + offset at arrival)
    slack: float  # t_tick - t_arrival >= 0: how long it waited in the mailbox


@dataclass(frozen=True, slots=True)
class Late:
    """A sample that arrived after the tick that took its k (its take returned None)."""

    k: int
    delay: float
    slack: float  # t_tick of the take of k - t_arrival < 0


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


class Mailbox(Generic[S]):
    """Samples keyed by step index k; the consumer takes k = n - d at tick n.

    push(sample, t_arrival) first checks the sample's clock: delay = t_arrival - (t_send + offset)
    must lie in [-max_future_s, max_age_s], else it is refused (`future_t_send`, `old_t_send`);
    then it stores the sample under sample.k if `next_k <= k < next_k + ahead` and k is new
    (beyond: `out_of_window`); take(k, t_tick) hands it out (or None) and moves `next_k` to k + 1. The k passed
    to take() must increase; the k jumped over are `skipped` (not takes), and samples waiting for
    them are `discarded`. Arrivals for a k below next_k are `stale`; if the k was taken and found
    empty, the first such arrival moves that take from `lost` to `late`.

    A refused sample (REFUSALS) is counted and nothing else: it takes no slot, marks no k seen
    (so it can never turn a genuine copy into a duplicate) and is not in the delay statistics.

    Counter identities (checked by the tests), at any time:
      pushed   == accepted + duplicate + stale + out_of_window + rejected + future_t_send + old_t_send
      takes    == taken_ok + late + lost
      accepted == taken_ok + discarded + depth
    late = a sample for a taken k arrived, after its tick; lost = nothing for it has arrived (yet).

    Bounded memory: at most `ahead` samples wait (keys in [next_k, next_k + ahead), so a flood of
    future k is refused as out_of_window and never evicts a genuine sample); the state of the
    `window` most recently consumed k is kept in a fixed ring (slot k % window) to tell a duplicate
    from a late arrival and to know the tick time of a late one. An arrival for a k older than
    that is stale without being classified (its delay is still recorded). `drain_late()` keeps at
    most `window` entries between calls (the oldest are forgotten). Delay statistics cover every
    first copy that is accepted or stale; slack statistics every taken sample and every late one.
    """

    def __init__(self, window: int = WINDOW, capacity: int | None = None, start: int = 0,
                 stats_window: int = STATS_WINDOW, ahead: int | None = None,
                 max_future_s: float = math.inf, max_age_s: float = math.inf):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        ahead = window if ahead is None else ahead
        if ahead < 1:
            raise ValueError(f"ahead must be >= 1, got {ahead}")
        capacity = ahead if capacity is None else capacity
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if not (max_future_s >= 0 and max_age_s >= 0):
            raise ValueError(f"max_future_s and max_age_s must be >= 0, got {max_future_s}, {max_age_s}")
        self.window = int(window)
        self.ahead = int(ahead)
        self.capacity = int(capacity)
        self.max_future_s = float(max_future_s)
        self.max_age_s = float(max_age_s)
        self.offset = 0.0
        self._next = int(start)  # smallest k the consumer may still take
        self._last_taken: int | None = None
        self._box: dict[int, tuple[S, float, float]] = {}  # k -> (sample, t_arrival, delay)
        self._ring_k = [None] * self.window  # consumed k in slot k % window
        self._ring_state = [0] * self.window
        self._ring_t = [0.0] * self.window  # time of the take that consumed or skipped k
        self._late: deque[Late] = deque(maxlen=self.window)
        self.delays = Stats(stats_window)
        self.slacks = Stats(stats_window)
        self.last_delay: float | None = None
        self.arrived: list[float] | None = None  # track_arrivals(): delays since the last drain_arrivals()
        self._late_box: dict[int, tuple[S, float, float]] = {}  # track_arrivals(): late copies, for retake()
        self.retaken = 0
        self.pushed = self.accepted = self.duplicate = self.stale = self.out_of_window = self.rejected = 0
        self.future_t_send = self.old_t_send = 0
        self.takes = self.taken_ok = self.late = self.lost = self.skipped = self.discarded = 0

    # --- configuration ---------------------------------------------------------------------------

    def set_clock_offset(self, offset: float) -> None:
        """offset = receiver_clock - sender_clock, used for the delay of the arrivals that follow."""
        self.offset = _finite("offset", offset)

    # --- producer side -----------------------------------------------------------------------------

    def push(self, sample: S, t_arrival: float) -> str:
        """Offer a sample that arrived at t_arrival (receiver clock). Returns one of OUTCOMES."""
        t_arrival = _finite("t_arrival", t_arrival)
        k = sample.k
        self.pushed += 1
        # O(1) refusals first: nothing below this block runs for a refused sample
        delay = t_arrival - (sample.t_send + self.offset)
        if delay < -self.max_future_s:
            self.future_t_send += 1
            return FUTURE_T_SEND
        if delay > self.max_age_s:
            self.old_t_send += 1
            return OLD_T_SEND
        if k >= self._next:
            if k - self._next >= self.ahead:
                self.out_of_window += 1
                return OUT_OF_WINDOW
            if k in self._box:
                self.duplicate += 1
                return DUPLICATE
            if len(self._box) >= self.capacity:
                self.rejected += 1
                return REJECTED
            delay = self._delay(sample, t_arrival)
            self._box[k] = (sample, t_arrival, delay)
            self.accepted += 1
            return ACCEPTED
        # k was consumed (taken or skipped), or is older than the start
        i = k % self.window
        if self._ring_k[i] == k:
            state = self._ring_state[i]
            if state in (_TAKEN, _LATE, _SKIPPED_SEEN):
                self.duplicate += 1
                return DUPLICATE
            delay = self._delay(sample, t_arrival)
            if state == _MISSING:
                self._ring_state[i] = _LATE
                self.lost -= 1
                self.late += 1
                slack = self._ring_t[i] - t_arrival
                self.slacks.add(slack)
                self._late.append(Late(k, delay, slack))
                if self.arrived is not None:  # an adaptive playout may retake it (retake())
                    self._late_box[k] = (sample, t_arrival, delay)
                    while len(self._late_box) > self.ahead:  # bounded: the oldest go (insertion order)
                        del self._late_box[next(iter(self._late_box))]
            else:  # _SKIPPED: no tick of its own, not a late take
                self._ring_state[i] = _SKIPPED_SEEN
        else:
            self._delay(sample, t_arrival)
        self.stale += 1
        return STALE

    def push_copy(self, k: int, t_send: float, t_arrival: float) -> str | None:
        """An exact byte copy of a sample push() accepted (the receiver knew its bytes before decoding:
        RecentCopies): counted as push() would count that second copy (DUPLICATE, or the time
        refusals first), without decoding or verifying it. None when push() would classify it
        otherwise (its k consumed and forgotten, or skipped unseen): the caller decodes it as usual."""
        delay = _finite("t_arrival", t_arrival) - (t_send + self.offset)
        if delay < -self.max_future_s or delay > self.max_age_s:
            return None
        if k >= self._next:
            dup = k in self._box and k - self._next < self.ahead
        else:
            i = k % self.window
            dup = self._ring_k[i] == k and self._ring_state[i] in (_TAKEN, _LATE, _SKIPPED_SEEN)
        if not dup:
            return None
        self.pushed += 1
        self.duplicate += 1
        return DUPLICATE

    def _delay(self, sample: S, t_arrival: float) -> float:
        delay = t_arrival - (sample.t_send + self.offset)
        self.delays.add(delay)
        self.last_delay = delay
        if self.arrived is not None:
            self.arrived.append(delay)
        return delay

    def track_arrivals(self) -> None:
        """Keep the delay of every first copy (accepted or stale) until drain_arrivals(): the input of
        an adaptive playout's delay manager (delay_manager.py), drained every tick."""
        if self.arrived is None:
            self.arrived = []

    def retake(self, k: int, t_tick: float) -> Taken[S] | None:
        """A k taken before and found missing, taken again from its late copy if that has arrived (an
        adaptive playout's rewinding raise, Retimer.schedule; with track_arrivals only). Not a take: the
        counters of the first take stand (it stays `late`); `retaken` counts these."""
        got = self._late_box.pop(k, None)
        if got is None:
            return None
        self.retaken += 1
        sample, t_arrival, delay = got
        return Taken(sample, t_arrival, delay, t_tick - t_arrival)

    def drain_arrivals(self) -> list[float]:
        out, self.arrived = self.arrived or [], [] if self.arrived is not None else None
        return out

    # --- consumer side ----------------------------------------------------------------------------

    def take(self, k: int, t_tick: float) -> Taken[S] | None:
        """At the tick that consumes k (time t_tick, receiver clock): the sample of k, or None
        (lost so far; the caller conceals it). k must be >= next_k (so it increases from take to
        take); the k in between are skipped and their waiting samples discarded."""
        t_tick = _finite("t_tick", t_tick)
        if k < self._next:
            raise ValueError(f"take({k}) after take({self._last_taken}): k must increase "
                             f"(next is {self._next})")
        if k > self._next:
            self._skip(k, t_tick)
        self._next = k + 1
        self._last_taken = k
        self.takes += 1
        got = self._box.pop(k, None)
        i = k % self.window
        self._ring_k[i] = k
        self._ring_t[i] = t_tick
        if got is None:
            self._ring_state[i] = _MISSING
            self.lost += 1
            return None
        self._ring_state[i] = _TAKEN
        self.taken_ok += 1
        sample, t_arrival, delay = got
        slack = t_tick - t_arrival
        self.slacks.add(slack)
        return Taken(sample, t_arrival, delay, slack)

    def _skip(self, k: int, t_tick: float) -> None:
        n = k - self._next
        self.skipped += n
        if self._box:
            if n <= len(self._box):
                gone = [kk for kk in range(self._next, k) if kk in self._box]
            else:
                gone = [kk for kk in self._box if kk < k]
            for kk in gone:
                del self._box[kk]
            self.discarded += len(gone)
            seen = set(gone)
        else:
            seen = set()
        for kk in range(max(self._next, k - self.window), k):  # only the last `window` are kept
            i = kk % self.window
            self._ring_k[i] = kk
            self._ring_t[i] = t_tick
            self._ring_state[i] = _SKIPPED_SEEN if kk in seen else _SKIPPED

    def drain_late(self) -> list[Late]:
        """The late arrivals (arrived after the take of their k) since the previous call."""
        out = list(self._late)
        self._late.clear()
        return out

    # --- observation -----------------------------------------------------------------------------

    @property
    def depth(self) -> int:
        """Samples waiting for their take."""
        return len(self._box)

    @property
    def next_k(self) -> int:
        return self._next

    @property
    def last_taken(self) -> int | None:
        return self._last_taken

    def stats(self, defer: bool = False) -> dict[str, Any]:
        """Counts and the delay and slack statistics (defer: see Stats.summary)."""
        return {
            "pushed": self.pushed,
            "accepted": self.accepted,
            "duplicate": self.duplicate,
            "stale": self.stale,
            "out_of_window": self.out_of_window,
            "rejected": self.rejected,
            "future_t_send": self.future_t_send,
            "old_t_send": self.old_t_send,
            "takes": self.takes,
            "taken_ok": self.taken_ok,
            "late": self.late,
            "lost": self.lost,
            "skipped": self.skipped,
            "discarded": self.discarded,
            "retaken": self.retaken,
            "depth": self.depth,
            "window": self.window,
            "ahead": self.ahead,
            "max_future_s": self.max_future_s,
            "max_age_s": self.max_age_s,
            "offset": self.offset,
            "delay": self.delays.summary(defer),
            "slack": self.slacks.summary(defer),
        }


RETIME_MODES = ("stepwise", "at-once")


class Retimer:
    """The k a consumer takes at tick n when its playout delay d changes on an agreed tick (issue 22).

    Before the switch tick k = n - d_old. From it on, d moves to d_new, either at once or one period
    per tick ("stepwise"). A larger d means the k to take goes back or stays: the consumer then
    *repeats* the last take (the slave waits: it is handed the same reference again, nothing is
    extrapolated) until n - d passes it. A smaller d jumps k forward: the steps in between are
    skipped (the mailbox discards their samples). at(n) -> (k, repeat, d): the k to take (the one
    taken before, when repeat), and the d in force at n, which the controller is designed for.
    Stepwise, d is always the age n - k of the sample handed over; at once, a repeat hands a sample
    younger than d (the design predicts beyond the present for those ticks). A rewinding raise
    (schedule(rewind=True), proposed in a gap) goes at once and flags `retake` for the k already
    consumed: the caller takes their late copies (Mailbox.retake), each of age d."""

    def __init__(self, d0: int, mode: str = "stepwise", lower_every: int = 1, raise_every: int = 1):
        """lower_every, raise_every: stepwise, a smaller (larger) d moves one period every this many ticks
        (1: every tick; a raise then repeats the take every tick until d is reached)."""
        if mode not in RETIME_MODES:
            raise ValueError(f"retime = {mode!r}: use one of {', '.join(RETIME_MODES)}")
        for name, v in (("lower_every", lower_every), ("raise_every", raise_every)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} = {v!r} must be an integer >= 1 (ticks)")
        self.raise_every = raise_every
        self.d = self.target = int(d0)
        self.mode = mode
        self.lower_every = lower_every
        self._moved_at: int | None = None
        self.n_switch: int | None = None
        self.last_k: int | None = None
        self.rewind = False   # the scheduled change rewinds (below)
        self.retake = False   # the last at() hands a k already consumed: take its late copy (Mailbox.retake)
        self._hw: int | None = None  # the highest k consumed
        self._rewinding = False  # a rewind in progress: k below _hw are retaken
        self.repeats = self.skips = self.retakes = 0

    def schedule(self, n_switch: int, d_new: int, rewind: bool = False) -> None:
        """From tick n_switch on, move d to d_new. rewind (a raise proposed while the consumer was missing
        its samples, i.e. in a gap): at once, and the k already consumed (missing) are taken again from
        the copies that arrived late (Mailbox.retake) instead of repeating the missing take."""
        self.n_switch, self.target, self.rewind = int(n_switch), int(d_new), bool(rewind)

    @property
    def pending(self) -> bool:
        return self.n_switch is not None

    def at(self, n: int) -> tuple[int, bool, int]:
        if self.n_switch is not None and n >= self.n_switch:
            if self.rewind and self.target > self.d:
                self.d, self._rewinding, self.rewind = self.target, True, False
            elif self.mode == "at-once":
                self.d = self.target
            elif self.target > self.d and (self._moved_at is None or n - self._moved_at >= self.raise_every):
                self.d += 1
                self._moved_at = n
            elif self.target < self.d and (self._moved_at is None or n - self._moved_at >= self.lower_every):
                self.d -= 1
                self._moved_at = n
            if self.d == self.target:
                self.n_switch = self._moved_at = None
        k = n - self.d
        self.retake = False
        if self.last_k is not None and k <= self.last_k:
            if self._rewinding:  # back onto the late copies of the steps it missed
                self.retake, self.last_k = True, k
                self.retakes += 1
                return k, False, self.d
            self.repeats += 1
            return self.last_k, True, self.d
        if self._rewinding and self._hw is not None and k <= self._hw:  # still below what was consumed before
            self.retake = True
            self.retakes += 1
            self.last_k = k
            return k, False, self.d
        self._rewinding = False
        if self.last_k is not None and k > self.last_k + 1:
            self.skips += k - self.last_k - 1
        self.last_k = self._hw = k
        return k, False, self.d


class RecentCopies:
    """The identities (exact bytes) of the most recent `size` copies a receiver decoded, with what it
    learnt from each: (k, t_send) of an accepted sample, or the reason a deterministic refusal gave
    (a forged or malformed payload is refused for the same reason every time). A flood of exact copies
    is then refused with a dict lookup before any decoding or MAC (docs/safety.md). Bounded: a fixed
    ring of keys evicts the oldest."""

    def __init__(self, size: int = 4096):
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self.size = int(size)
        self._seen: dict[bytes, tuple[int, float] | str] = {}
        self._ring: list[bytes | None] = [None] * self.size
        self._i = 0
        self.hits = 0

    def get(self, ident: bytes) -> tuple[int, float] | str | None:
        v = self._seen.get(ident)
        if v is not None:
            self.hits += 1
        return v

    def put(self, ident: bytes, what: tuple[int, float] | str) -> None:
        if ident in self._seen:
            self._seen[ident] = what
            return
        old = self._ring[self._i]
        if old is not None:
            self._seen.pop(old, None)
        self._ring[self._i] = ident
        self._i = (self._i + 1) % self.size
        self._seen[ident] = what

    def __len__(self) -> int:
        return len(self._seen)
