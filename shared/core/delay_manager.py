"""Adaptive playout delay: a delay manager per direction (pure; issue 22, docs/adaptive-h.md).

The paper designs for one constant delay h = d Ts, and the playout (playout.py) holds every sample to
it. A real path changes its delay. Like WebRTC NetEQ's delay manager, this one learns h from the
measured one-way delay of every sample (delay = t_arrival - (t_send + offset), reconstructed by the
playout) and proposes a new d in whole periods, clamped to [d_min, d_max]:

* **Histogram of the per-interval maximum** (NetEQ): the largest delay of each `interval_s` goes into
  a histogram of `bucket_s` buckets with forgetting: every interval the weights are multiplied by
  `forget` and the new interval's bucket gets 1 - forget. The estimate is the `quantile` of that
  histogram (the upper edge of its bucket).
* **Required d for a delay D.** The sample of state k is created at (k - 1) Ts and taken at tick
  k + d, so it is on time when D + transport <= (d + 1) Ts: d_req(D) = ceil((D + margin) / Ts) - 1,
  margin = the transport and the clock bound (`margin_s`).
* **Raise quickly, ahead of a rising delay.** A delay past h now costs concealed samples and holds,
  and a change takes effect only `lead` periods after it is proposed (the switch tick is agreed with
  the other end, adaptive.py), and the next one no sooner than `lead` periods after that. So each
  delay D is judged as it will be at the switch, D + slope x lead Ts, with slope = the smaller of
  the last two differences of the per-interval *minima*, per second, if > 0 (a ramp gives its rate
  1.5 s after it starts; a step rises in one interval only, and outliers do not move minima: neither
  is extrapolated; below SLOPE_MIN it is 0), plus `guard_s`. As soon as `confirm` samples of the
  current or the previous interval need more than d so judged, d is raised to d_req of the largest recent delay projected over 2 lead (until
  the next change can take effect), never below the quantile's d, plus `up_headroom` periods. A
  single outlier (fewer than `confirm` samples) never raises h, and its interval only weighs
  1 - forget in the histogram.
* **Lower slowly, with hysteresis.** d is lowered to the quantile's d only when that is
  at least `down_hysteresis` periods below the current d for `down_hold_s` without a break: the
  histogram must first forget the high delays (with forget f and quantile q, ln(1 - q) / ln(f)
  intervals after a step down: 10 intervals = 5 s at the defaults), and never while the slope is > 0.

Time is the receiver's tick index n (an explicit argument): the manager is fed the delays of the
samples that arrived by tick n, then asked at tick n. No clock, no threads.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

RAISE, LOWER = "raise", "lower"
# s/s: a smaller rise of the per-interval minima is no ramp (transport and clock jitter of a constant path:
# 5 ms per 0.5 s interval), so that a flat path is judged the same offline and distributed
SLOPE_MIN = 0.01


@dataclass(frozen=True)
class DelayManagerConfig:
    """Parameters of one direction's delay manager (scenario [playout], docs/adaptive-h.md)."""

    h_min: float = 0.05            # s: smallest playout delay proposed
    h_max: float = 2.0             # s: largest playout delay proposed
    quantile: float = 0.97         # of the per-interval maximum delay
    forget: float = 0.7            # histogram forgetting per interval (NetEQ: 0.983 per 0.5 s)
    interval_s: float = 0.5        # s: one histogram entry (the interval's largest delay) per interval
    bucket_s: float = 0.01         # s: histogram resolution
    margin_s: float = 0.01         # s: transport and clock bound added to a delay
    confirm: int = 3               # samples needing more than d, within two intervals, that raise d
    up_headroom: int = 1           # periods added on a raise (so a slowly rising delay raises less often)
    guard_s: float = 0.01          # s: a delay this close to what h covers already counts as needing more
    down_hysteresis: int = 2       # periods the quantile's d must lie below d to lower it
    down_hold_s: float = 1.0       # s: ... without a break

    def validate(self, Ts: float) -> None:
        problems = []
        for name in ("h_min", "h_max", "interval_s", "bucket_s", "down_hold_s", "guard_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                problems.append(f"{name} = {v!r} must be a number >= 0 (s)")
        if not problems:
            if self.h_max < self.h_min:
                problems.append(f"h_max = {self.h_max} must be >= h_min = {self.h_min}")
            for name in ("h_min", "h_max"):
                v = getattr(self, name)
                if abs(round(v / Ts) * Ts - v) > 1e-9:
                    problems.append(f"{name} = {v} must be a multiple of Ts = {Ts}")
            if self.interval_s < Ts or self.bucket_s <= 0:
                problems.append(f"interval_s = {self.interval_s} must be >= Ts and bucket_s > 0")
        if not (0.5 <= self.quantile < 1.0):
            problems.append(f"quantile = {self.quantile!r} must be in [0.5, 1) (e.g. 0.97 to 0.995)")
        if not (0.0 < self.forget < 1.0):
            problems.append(f"forget = {self.forget!r} must be in (0, 1)")
        if not (math.isfinite(self.margin_s) and self.margin_s >= 0):
            problems.append(f"margin = {self.margin_s!r} must be >= 0 (s)")
        for name in ("confirm", "up_headroom", "down_hysteresis"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "confirm" else 0):
                problems.append(f"{name} = {v!r} must be an integer >= {1 if name == 'confirm' else 0}")
        if problems:
            raise ValueError("invalid [playout]: " + "; ".join(problems))


@dataclass(frozen=True)
class Proposal:
    """A new playout delay for one direction: d (periods) and why."""

    d_old: int
    d_new: int
    kind: str       # RAISE or LOWER
    reason: str


class DelayManager:
    """One direction: feed(n, delays) with the delays of the samples that arrived by tick n, then
    propose(n) -> a Proposal or None. accept(d) tells it the d in force (after an agreed switch)."""

    def __init__(self, cfg: DelayManagerConfig, Ts: float, d0: int):
        cfg.validate(Ts)
        self.cfg, self.Ts = cfg, Ts
        self.d_min, self.d_max = round(cfg.h_min / Ts), round(cfg.h_max / Ts)
        self.d = min(max(int(d0), self.d_min), self.d_max)
        self.steps_per_interval = max(1, round(cfg.interval_s / Ts))
        nb = math.ceil((cfg.h_max + Ts + 10 * cfg.interval_s) / cfg.bucket_s) + 1
        self.hist = np.zeros(nb)
        self.hist[min(nb - 1, self._bucket(self.d * Ts))] = 1.0  # the prior: the starting h
        self._n0: int | None = None
        self._cur_max = self._cur_proj = -math.inf  # this interval's largest delay, and projected
        self._cur_min = math.inf
        self._over = deque([0, 0], maxlen=2)   # samples needing more than d: previous, current interval
        self._recent_max = deque([-math.inf, -math.inf], maxlen=2)
        self._minima: deque[float] = deque(maxlen=3)  # the last per-interval minima (intervals with samples)
        self.slope = 0.0  # s of delay per s, >= 0 (the rise of a ramp)
        self._low_since: int | None = None
        self.intervals = 0
        self.samples = 0

    # --- the estimate --------------------------------------------------------------------------------

    def d_req(self, delay: float) -> int:
        """Periods of playout a delay needs: D + margin <= (d + 1) Ts."""
        return max(0, math.ceil((delay + self.cfg.margin_s) / self.Ts - 1.0 - 1e-9))

    def _bucket(self, delay: float) -> int:
        return max(0, math.floor(delay / self.cfg.bucket_s))

    def quantile_delay(self) -> float:
        """The `quantile` of the histogram of per-interval maxima (upper edge of its bucket)."""
        c = np.cumsum(self.hist)
        i = int(np.searchsorted(c, self.cfg.quantile * c[-1] - 1e-12))
        return (min(i, self.hist.size - 1) + 1) * self.cfg.bucket_s

    def d_quantile(self) -> int:
        # the bucket's upper edge, less a hair: a delay on a bucket edge needs its own d, not the next
        return self.d_req(self.quantile_delay() - 1e-9)

    def _clamp(self, d: int) -> int:
        return min(max(d, self.d_min), self.d_max)

    # --- input ---------------------------------------------------------------------------------------

    def feed(self, n: int, delays: list[float] | tuple[float, ...], lead: int = 0) -> None:
        """The delays of the samples that arrived since the previous call, by tick n (in arrival order);
        lead: periods from a proposal now to its switch tick (each delay is judged as projected to then)."""
        if self._n0 is None:
            self._n0 = n
        while n - self._n0 >= self.steps_per_interval:
            self._close_interval()
            self._n0 += self.steps_per_interval
        for x in delays:
            x = float(x)
            if not math.isfinite(x):
                continue
            self.samples += 1
            self._cur_max = max(self._cur_max, x)
            self._cur_min = min(self._cur_min, x)
            self._cur_proj = max(self._cur_proj, x + 2 * self.slope * lead * self.Ts)
            if self.d_req(x + self.slope * lead * self.Ts + self.cfg.guard_s) > self.d:
                self._over[-1] += 1

    def _close_interval(self) -> None:
        f = self.cfg.forget
        if math.isfinite(self._cur_max):  # an interval without samples (an outage) adds nothing
            self.hist *= f
            self.hist[min(self.hist.size - 1, self._bucket(self._cur_max))] += 1.0 - f
            self._minima.append(self._cur_min)
            if len(self._minima) == self._minima.maxlen:
                m = list(self._minima)
                slope = float(np.min(np.diff(m))) / self.cfg.interval_s
                self.slope = slope if slope > SLOPE_MIN else 0.0
        self._recent_max.append(self._cur_proj)
        self._cur_max = self._cur_proj = -math.inf
        self._cur_min = math.inf
        self._over.append(0)
        self.intervals += 1

    # --- output --------------------------------------------------------------------------------------

    def propose(self, n: int) -> Proposal | None:
        """A change of d, or None. Does not change d itself: accept() does, at the agreed switch."""
        c, dq = self.cfg, self.d_quantile()
        if sum(self._over) >= c.confirm:
            worst = max(self._cur_proj, *self._recent_max)
            d_new = self._clamp(max(self.d_req(worst), dq) + c.up_headroom)
            if d_new > self.d:
                self._low_since = None
                return Proposal(self.d, d_new, RAISE,
                                f"{sum(self._over)} samples in the last {2 * c.interval_s:g} s needed more than "
                                f"h = {self.d * self.Ts:.3g} s (largest delay {worst:.3f} s)")
        target = self._clamp(dq)
        if target <= self.d - c.down_hysteresis and self.slope == 0.0:  # never while the delay rises
            if self._low_since is None:
                self._low_since = n
            if (n - self._low_since) * self.Ts >= c.down_hold_s:
                self._low_since = None
                return Proposal(self.d, target, LOWER,
                                f"the {c.quantile:g} quantile of the per-{c.interval_s:g} s maximum delay "
                                f"({self.quantile_delay():.3f} s) has needed only h = {target * self.Ts:.3g} s "
                                f"for {c.down_hold_s:g} s")
        else:
            self._low_since = None
        return None

    def accept(self, d: int) -> None:
        """The d now in force: samples are judged against it from here on."""
        self.d = int(d)
        self._over = deque([0, 0], maxlen=2)
        self._low_since = None


def switch_lead(d_back: int, margin_s: float, Ts: float) -> int:
    """Periods between a proposal and its switch: the proposal travels the other direction, whose
    samples take at most its playout delay (d_back periods, plus one of slack) and the margin."""
    return d_back + 1 + max(1, math.ceil(margin_s / Ts))


__all__ = ["LOWER", "RAISE", "DelayManager", "DelayManagerConfig", "Proposal", "switch_lead"]
