"""Real-time loop timing: absolute deadlines (no drift), period error and missed deadlines.

`PeriodStats` is pure (timestamps in, statistics out); `Ticker` adds the clock and the sleep.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from .playout import summary_stats


@dataclass
class PeriodStats:
    """Tick n is due at epoch + n Ts. Period error = actual start - due time (>= 0 when sleeping);
    a deadline is missed when the work of tick n ends after tick n+1 is due."""

    Ts: float
    errors: list[float] = field(default_factory=list)
    missed: int = 0
    ticks: int = 0

    def record(self, due: float, start: float, end: float) -> None:
        self.ticks += 1
        self.errors.append(start - due)
        if end > due + self.Ts:
            self.missed += 1

    def summary(self) -> dict:
        s = summary_stats([e * 1e3 for e in self.errors])
        return {"ticks": self.ticks, "missed_deadlines": self.missed, "period_error_ms": s}


_NEVER = threading.Event()


def sleep(seconds: float) -> None:
    """time.sleep through a timed wait: libfaketime 0.9.10 breaks Python's clock_nanosleep when it
    fakes only CLOCK_REALTIME (FAKETIME_DONT_FAKE_MONOTONIC=1, the mode our skewed-clock tests use)."""
    if seconds > 0:
        _NEVER.wait(seconds)


class Ticker:
    def __init__(self, epoch: float, Ts: float, clock: Callable[[], float] = time.time,
                 sleep: Callable[[float], None] = sleep):
        self.epoch, self.Ts, self.clock, self._sleep = epoch, Ts, clock, sleep
        self.stats = PeriodStats(Ts)
        self._due = epoch
        self._start = epoch

    def wait(self, n: int) -> float:
        """Sleep until tick n is due; returns the actual start time."""
        self._due = self.epoch + n * self.Ts
        while True:
            remaining = self._due - self.clock()
            if remaining <= 0:
                break
            # sleep most of it, then spin briefly: a timed wait overshoots by ~0.1 ms
            self._sleep(remaining - 0.0005 if remaining > 0.002 else 0.0)
        self._start = self.clock()
        return self._start

    def done(self) -> float:
        end = self.clock()
        self.stats.record(self._due, self._start, end)
        return end
