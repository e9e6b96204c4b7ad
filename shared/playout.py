"""Constant-delay playout buffer (FIFO queueing of the paper, section 3).

The paper assumes constant and equal delays h; a random network delay is turned into a constant
one by holding every sample until t_send + h. Pure module: every time is an explicit argument.

Timeline of one sample carrying state k, created by the sender at its clock time t_send:

    t_rel = t_send + offset + h + guard        (receiver clock)

offset = receiver_clock - sender_clock; guard absorbs transport so a channel emulating exactly h
makes nothing late. The receiver calls push() on arrival, release_due(now) on each tick, then
take(k) for the step it needs.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

ACCEPTED = "accepted"
DUPLICATE = "duplicate"  # same k already seen (buffered, released, dropped late or taken)
LATE = "late"  # arrived after its release instant: dropped
STALE = "stale"  # k already consumed (or skipped) by the consumer: dropped
REJECTED = "rejected"  # buffer full (capacity): dropped, not remembered
OUTCOMES = (ACCEPTED, DUPLICATE, LATE, STALE, REJECTED)


def summary_stats(values: Iterable[float]) -> dict[str, Any]:
    """n, mean, min, median, p99, max of a sequence; the statistics are None when it is empty."""
    x = np.asarray(list(values), dtype=float)
    if x.size == 0:
        return {"n": 0, "mean": None, "min": None, "median": None, "p99": None, "max": None}
    return {
        "n": int(x.size),
        "mean": float(np.mean(x)),
        "min": float(np.min(x)),
        "median": float(np.median(x)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
    }


class Stamped(Protocol):
    @property
    def k(self) -> int: ...

    @property
    def t_send(self) -> float: ...


S = TypeVar("S", bound=Stamped)


@dataclass(frozen=True, slots=True)
class Release(Generic[S]):
    k: int
    t_rel: float  # scheduled release instant (receiver clock)
    t_release: float  # the `now` at which release_due() released it
    release_error: float  # t_release - t_rel, >= 0; tick granularity of the caller
    sample: S


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def _bounded_add(d: dict[int, None], k: int, limit: int) -> None:
    # Insertion-ordered dict used as a bounded set: forget the oldest entries first.
    d[k] = None
    while len(d) > limit:
        del d[next(iter(d))]


class PlayoutBuffer(Generic[S]):
    """Releases samples at t_send + offset + h + guard, hands them out by step index k.

    Counter identities (checked by the tests):
      pushed == accepted + duplicate + dropped_late + stale + rejected
      takes  == taken_ok + late + lost + early
    `late`, `lost` and `early` cover the consumed range only (every k passed to take()):
      late  = a sample for k arrived, but after its release instant (before or after the take);
      lost  = nothing for k has arrived (yet: a later arrival moves the k from lost to late);
      early = the sample was buffered but not yet released when take(k) came (a consumer that
              calls release_due(now) before take(k) with now >= t_rel never sees this).
    `dropped_late` counts arrivals dropped as late, whether or not their k is consumed later.
    Bookkeeping of seen/missing k is bounded (about 2 * capacity entries); a sample more than that
    many steps old is classified stale without telling duplicate from late.
    """

    def __init__(self, h: float, guard: float = 0.005, capacity: int = 4096, history: int = 100_000):
        self.h = _finite("h", h)
        self.guard = _finite("guard", guard)
        if self.h < 0 or self.guard < 0:
            raise ValueError(f"h and guard must be >= 0, got h={self.h}, guard={self.guard}")
        if capacity < 1 or history < 1:
            raise ValueError(f"capacity and history must be >= 1, got {capacity}, {history}")
        self.capacity = int(capacity)
        self.offset = 0.0
        # Heap of (t_send, k): t_rel is t_send shifted by one common amount, so the order
        # survives offset updates without re-heapifying.
        self._heap: list[tuple[float, int]] = []
        self._buffered: dict[int, S] = {}
        self._released: dict[int, S] = {}
        self._seen: dict[int, None] = {}
        self._late_pending: dict[int, None] = {}  # dropped late, k not consumed yet
        self._missing: dict[int, None] = {}  # taken, returned None, nothing arrived yet
        self._last_taken: int | None = None
        self._delays: deque[float] = deque(maxlen=history)
        self._release_errors: deque[float] = deque(maxlen=history)
        self.pushed = self.accepted = self.duplicate = self.dropped_late = 0
        self.stale = self.rejected = self.released = 0
        self.takes = self.taken_ok = self.late = self.lost = self.early = self.skipped = 0

    # --- configuration ---------------------------------------------------------------------------

    @property
    def playout_delay(self) -> float:
        """Constant delay between sender clock at creation and release: h + guard."""
        return self.h + self.guard

    def set_clock_offset(self, offset: float) -> None:
        """offset = receiver_clock - sender_clock. Applies to buffered samples too."""
        self.offset = _finite("offset", offset)

    def release_time(self, t_send: float) -> float:
        return t_send + self.offset + self.h + self.guard

    # --- producer side -----------------------------------------------------------------------------

    def push(self, sample: S, t_arrival: float) -> str:
        """Offer a sample that arrived at t_arrival (receiver clock). Returns one of OUTCOMES."""
        t_arrival = _finite("t_arrival", t_arrival)
        k = sample.k
        self.pushed += 1
        if k in self._seen or k in self._buffered or k in self._released:
            self.duplicate += 1
            return DUPLICATE
        self._delays.append(t_arrival - (sample.t_send + self.offset))
        if self._last_taken is not None and k <= self._last_taken:
            self.stale += 1
            self._remember(k)
            if k in self._missing:  # it did arrive after all, too late to be used
                del self._missing[k]
                self.lost -= 1
                self.late += 1
            return STALE
        if t_arrival > self.release_time(sample.t_send):
            self.dropped_late += 1
            self._remember(k)
            _bounded_add(self._late_pending, k, self.capacity)
            return LATE
        if len(self._buffered) + len(self._released) >= self.capacity:
            self.rejected += 1
            return REJECTED
        self.accepted += 1
        self._remember(k)
        self._buffered[k] = sample
        heapq.heappush(self._heap, (sample.t_send, k))
        return ACCEPTED

    def _remember(self, k: int) -> None:
        _bounded_add(self._seen, k, 2 * self.capacity)

    # --- release ---------------------------------------------------------------------------------------

    def _drop_stale_heads(self) -> None:
        # Entries purged by take() stay in the heap until they reach the top.
        while self._heap:
            t_send, k = self._heap[0]
            s = self._buffered.get(k)
            if s is not None and s.t_send == t_send:
                return
            heapq.heappop(self._heap)

    def next_release_time(self) -> float | None:
        """Release instant of the earliest buffered sample, None when nothing is buffered."""
        self._drop_stale_heads()
        return self.release_time(self._heap[0][0]) if self._heap else None

    def release_due(self, now: float) -> list[Release[S]]:
        """Release every buffered sample with t_rel <= now, in t_rel order (ties by k)."""
        now = _finite("now", now)
        out: list[Release[S]] = []
        while True:
            self._drop_stale_heads()
            if not self._heap:
                break
            t_send, k = self._heap[0]
            t_rel = self.release_time(t_send)
            if t_rel > now:
                break
            heapq.heappop(self._heap)
            sample = self._buffered.pop(k)
            self._released[k] = sample
            self.released += 1
            self._release_errors.append(now - t_rel)
            out.append(Release(k, t_rel, now, now - t_rel, sample))
        return out

    # --- consumer side ----------------------------------------------------------------------------

    def take(self, k: int, force: bool = False) -> S | None:
        """The released sample for step k, or None (missing: the caller conceals it).

        k must increase from call to call; samples for a skipped k are discarded (`skipped`).
        A sample that arrived but whose release instant has not come yet is `early`: with
        force=False it is dropped (None); with force=True it is released now and returned. Release
        instants follow t_send, so a sender whose loop created the sample late pushes its release
        past the consumer's tick although the network delivered it in time; force=True keeps it.
        """
        if self._last_taken is not None and k <= self._last_taken:
            raise ValueError(f"take({k}) after take({self._last_taken}): k must increase")
        self._last_taken = k
        self.takes += 1
        for store in (self._released, self._buffered):
            for old in [kk for kk in store if kk < k]:
                del store[old]
                self.skipped += 1
        for old in [kk for kk in self._late_pending if kk < k]:
            del self._late_pending[old]
        sample = self._released.pop(k, None)
        if sample is not None:
            self.taken_ok += 1
            return sample
        early = self._buffered.pop(k, None)
        if early is not None:
            self.early += 1
            if force:
                return early
        elif k in self._late_pending:
            del self._late_pending[k]
            self.late += 1
        else:
            self.lost += 1
            _bounded_add(self._missing, k, self.capacity)
        return None

    # --- observation -----------------------------------------------------------------------------

    @property
    def depth(self) -> int:
        """Samples buffered and not yet released."""
        return len(self._buffered)

    @property
    def ready(self) -> int:
        """Samples released and not yet taken."""
        return len(self._released)

    @property
    def last_taken(self) -> int | None:
        return self._last_taken

    @property
    def delays(self) -> list[float]:
        """Reconstructed one-way delays t_arrival - (t_send + offset) of non-duplicate arrivals."""
        return list(self._delays)

    @property
    def last_delay(self) -> float | None:
        return self._delays[-1] if self._delays else None

    def stats(self) -> dict[str, Any]:
        return {
            "pushed": self.pushed,
            "accepted": self.accepted,
            "duplicate": self.duplicate,
            "dropped_late": self.dropped_late,
            "stale": self.stale,
            "rejected": self.rejected,
            "released": self.released,
            "takes": self.takes,
            "taken_ok": self.taken_ok,
            "late": self.late,
            "lost": self.lost,
            "early": self.early,
            "skipped": self.skipped,
            "depth": self.depth,
            "ready": self.ready,
            "offset": self.offset,
            "playout_delay": self.playout_delay,
            "delay": summary_stats(self._delays),
            "release_error": summary_stats(self._release_errors),
        }
