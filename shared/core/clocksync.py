"""NTP-style clock offset and skew estimation from four-timestamp exchanges.

Pure: no sockets and no wall clock. Every time is an explicit argument, in seconds.

One exchange: the client sends at t1 (client clock), the server receives at t2 and replies at t3
(server clock), the client receives at t4 (client clock).

    offset  theta = ((t2 - t1) + (t3 - t4)) / 2      server minus client, at the client time (t1 + t4) / 2
    rtt     delta = (t4 - t1) - (t3 - t2)

Whatever the split of the round trip between the two directions, the true offset at the exchange lies in
theta +- delta/2 (the classic NTP bound). The estimator keeps a sliding window of exchanges and fits

    offset(t) = theta0 + skew * (t - t_ref)        (t on the client clock)

by weighted least squares on the lower RTT quantile of the window (weight 1/(delta/2 + delta_min/2)^2),
so heavy-tailed and asymmetric queueing delay hardly moves the estimate.

Stated uncertainty bound (`bound(t)`): every exchange i in the window is an interval constraint
|offset(t_i) - theta_i| <= delta_i/2 on the true linear offset. Intersecting the pairwise constraints gives a
hard interval [skew_lo, skew_hi] for the true skew (also clipped to +-max_skew_ppm, the a-priori
assumption that the two oscillators differ by at most that much). Then, for every i,

    |estimate(t) - true(t)| <= delta_i/2 + |fit(t_i) - theta_i| + max(skew_hi - skew, skew - skew_lo) * |t - t_i|

and bound(t) is the minimum of that over the window: half the best round trip near t, plus the fit's
residual there, plus a skew-extrapolation term. It holds as long as the clocks are linear over the window,
the true relative skew is within +-max_skew_ppm and the timestamps are honest. It ignores the (tiny) change of
offset during one exchange, skew * rtt / 2.

Dishonest exchanges (a stale or foreign reply) and clock steps are detected: an exchange whose interval is
inconsistent with the window (the pairwise constraints become infeasible) is held aside as a suspect.
`step_after` consecutive mutually consistent suspects mean that one of the two clocks stepped (the server's,
or the client's own: a step of t1/t4 moves the offset just the same, by minus the step): the estimator
re-bases. The old window is discarded whole and the suspects become the new window, so no estimate ever
mixes exchanges from before and after the step; the step's size (new minus old offset at the first
suspect) is recorded (`last_step`, `steps_detected`, `drain_events()`); a skew fitted before the step is
kept as the prior until the new window spans `min_span_s` (a step changes the offset, not the rates).
Isolated suspects (a single bad reply, or two) are dropped, never re-based on. A delayed reply is not a
suspect at all: its round trip is long, so its interval is wide and consistent.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Exchange:
    """One four-timestamp exchange and what it says on its own."""

    t1: float
    t2: float
    t3: float
    t4: float

    @property
    def offset(self) -> float:
        return ((self.t2 - self.t1) + (self.t3 - self.t4)) / 2.0

    @property
    def rtt(self) -> float:
        return (self.t4 - self.t1) - (self.t3 - self.t2)

    @property
    def t_mid(self) -> float:
        """Client time the offset sample refers to."""
        return (self.t1 + self.t4) / 2.0

    @property
    def half_width(self) -> float:
        # Clamped: a tiny negative rtt can only come from clock granularity.
        return max(self.rtt, 0.0) / 2.0


def _feasible(u: np.ndarray, th: np.ndarray, h: np.ndarray, prior: float) -> tuple[float, float]:
    """Hard skew interval allowed by interval constraints |theta(u_i) - th_i| <= h_i, theta linear.

    For a fixed slope s an intercept exists iff s*(u_j - u_i) <= th_j - th_i + h_i + h_j for all ordered
    pairs, so the feasible slopes are exactly the intersection of the pairwise slope intervals. Returns
    (lo, hi); lo > hi means infeasible.
    """
    lo, hi = -prior, prior
    n = len(u)
    if n < 2:
        return lo, hi
    du = u[None, :] - u[:, None]  # u_j - u_i
    dth = th[None, :] - th[:, None]
    hh = h[None, :] + h[:, None]
    pos = du > 0
    if np.any(pos):
        lo = max(lo, float(np.max((dth[pos] - hh[pos]) / du[pos])))
        hi = min(hi, float(np.min((dth[pos] + hh[pos]) / du[pos])))
    # Same instant: the two intervals must overlap whatever the slope.
    same = (du == 0) & ~np.eye(n, dtype=bool)
    if np.any(same) and np.any(np.abs(dth[same]) > hh[same]):
        return 1.0, -1.0
    return lo, hi


class ClockEstimator:
    """Offset and skew of a server clock relative to the local (client) clock.

    window: exchanges kept. quantile: fraction of the window (lowest RTT) used for the fit.
    max_skew_ppm: assumed worst-case relative skew of the two clocks (prior for the bound).
    step_after: consecutive consistent suspects that are taken as a clock step (of either clock).
    slack: seconds added to every exchange's half-width, to tolerate coarse clocks or slewing (0 = exact).
    min_span_s: the skew is fitted only once the fitted exchanges span this long (client time); before, a
      slope from a few seconds of noisy offsets would extrapolate worse than none: skew 0, clipped into
      the hard interval.
    """

    def __init__(self, window: int = 64, quantile: float = 0.5, max_skew_ppm: float = 500.0,
                 step_after: int = 3, slack: float = 0.0, min_span_s: float = 10.0) -> None:
        if window < 2:
            raise ValueError("window must be >= 2")
        if not 0.0 < quantile <= 1.0:
            raise ValueError("quantile must be in (0, 1]")
        self.window = window
        self.quantile = quantile
        self.max_skew = max_skew_ppm * 1e-6
        self.step_after = step_after
        self.slack = slack
        self.min_span_s = min_span_s
        self._ex: deque[Exchange] = deque(maxlen=window)
        self._suspects: list[Exchange] = []
        self.n_exchanges = 0
        self.n_rejected = 0
        self.n_steps = 0
        self.last_step: dict | None = None
        self._events: list[dict] = []
        self._skew_prior = 0.0  # skew used while the window spans less than min_span_s
        self._skew_fitted = False
        # Fit state; offset(t) = theta0 + skew * (t - t_ref).
        self._theta0 = 0.0
        self._skew = 0.0
        self._t_ref = 0.0
        self._skew_lo = -self.max_skew
        self._skew_hi = self.max_skew
        self._u = np.empty(0)
        self._bnd0 = np.empty(0)  # per exchange: h_i + |fit(t_i) - theta_i|

    # ----------------------------------------------------------------------------------------- input
    def add(self, t1: float, t2: float, t3: float, t4: float) -> bool:
        """Add one exchange. Returns True if it was accepted into the window (False: held as suspect)."""
        for v in (t1, t2, t3, t4):
            if not math.isfinite(v):
                raise ValueError("timestamps must be finite")
        if t4 < t1 or t3 < t2:
            raise ValueError(f"non-causal exchange: t4-t1={t4 - t1:.3g}, t3-t2={t3 - t2:.3g}")
        ex = Exchange(float(t1), float(t2), float(t3), float(t4))
        self.n_exchanges += 1
        if self._consistent(list(self._ex) + [ex]):
            self._ex.append(ex)
            self.n_rejected += len(self._suspects)  # an isolated suspect was a bad reply: drop it
            self._suspects.clear()
            self._refit()
            return True
        if self._suspects and not self._consistent(self._suspects + [ex]):
            self.n_rejected += len(self._suspects)
            self._suspects.clear()
        self._suspects.append(ex)
        if len(self._suspects) >= self.step_after:
            self._rebase(ex)
        return False

    def _rebase(self, last: Exchange) -> None:
        """A clock stepped (or the window was wrong): start over from the suspects alone."""
        first = self._suspects[0]
        had_fit = bool(self._ex)
        old = self.offset_at(first.t_mid)
        if self._skew_fitted:
            self._skew_prior = self._skew  # the rates did not change; keep the skew until refitted
        n_suspects = len(self._suspects)
        self.n_steps += 1
        self._ex.clear()
        self._ex.extend(self._suspects)
        self._suspects.clear()
        self._refit()
        new = self.offset_at(first.t_mid)
        step = {"kind": "clock_step", "step_s": new - old if had_fit else math.nan,
                "old_offset": old if had_fit else math.nan, "new_offset": new,
                "t_client": first.t_mid, "t_client_detected": last.t_mid,
                "exchanges": n_suspects, "n": self.n_steps, "bound": self.bound(last.t_mid)}
        self.last_step = step
        self._events.append(step)

    def _consistent(self, exs: list[Exchange]) -> bool:
        if len(exs) < 2:
            return True
        t0 = exs[0].t_mid
        u = np.array([e.t_mid - t0 for e in exs])
        th = np.array([e.offset for e in exs])
        h = np.array([e.half_width for e in exs]) + self.slack
        lo, hi = _feasible(u, th, h, self.max_skew)
        return lo <= hi

    def _refit(self) -> None:
        exs = list(self._ex)
        n = len(exs)
        t0 = exs[0].t_mid
        u = np.array([e.t_mid - t0 for e in exs])  # relative times keep float precision at 1e9 s
        th = np.array([e.offset for e in exs])
        h = np.array([e.half_width for e in exs]) + self.slack
        lo, hi = _feasible(u, th, h, self.max_skew)
        # Lower RTT quantile (at least 2 points, or all of them when the window is small).
        k = max(min(n, 2), math.ceil(self.quantile * n))
        sel = np.argsort(h, kind="stable")[:k]
        w = 1.0 / (h[sel] + h.min() + 1e-9) ** 2
        us, ths = u[sel], th[sel]
        uref = float(np.sum(w * us) / np.sum(w))
        du = us - uref
        sxx = float(np.sum(w * du * du))
        # Too short a time span for a slope: assume zero skew (within the prior) until there is one.
        fit_skew = sxx > 1e-12 and float(np.ptp(us)) >= self.min_span_s
        if fit_skew:
            skew = float(np.sum(w * du * (ths - np.average(ths, weights=w))) / sxx)
        else:
            skew = self._skew_prior  # 0 until a fit before a step said otherwise
        skew = min(max(skew, lo), hi)
        self._skew_fitted = fit_skew
        theta0 = float(np.sum(w * (ths - skew * du)) / np.sum(w))
        self._t_ref = t0 + uref
        self._theta0 = theta0
        self._skew = skew
        self._skew_lo, self._skew_hi = lo, hi
        self._u = u + t0  # absolute client times of the samples
        fit = theta0 + skew * (u - uref)
        self._bnd0 = h + np.abs(fit - th)

    # ---------------------------------------------------------------------------------------- output
    @property
    def ready(self) -> bool:
        return len(self._ex) > 0

    @property
    def steps_detected(self) -> int:
        return self.n_steps

    @property
    def pending(self) -> int:
        """Suspect exchanges held aside (> 0: maybe a step under way; the estimate is the old window's)."""
        return len(self._suspects)

    def drain_events(self) -> list[dict]:
        """Re-bases since the last call: {"kind": "clock_step", "step_s" (new - old offset), "old_offset",
        "new_offset", "t_client" (first exchange after the step), "t_client_detected", "exchanges", "n",
        "bound"}; times on the client clock."""
        ev, self._events = self._events, []
        return ev

    def offset_at(self, t_client: float) -> float:
        """Estimated server-minus-client offset at client time t_client (0.0 before any exchange)."""
        return self._theta0 + self._skew * (t_client - self._t_ref)

    def bound(self, t_client: float | None = None) -> float:
        """Uncertainty bound of offset_at(t_client) (see module doc); inf before any exchange.

        Default time: the latest exchange in the window.
        """
        if not self._ex:
            return math.inf
        if t_client is None:
            t_client = self._ex[-1].t_mid
        serr = max(self._skew_hi - self._skew, self._skew - self._skew_lo, 0.0)
        return float(np.min(self._bnd0 + serr * np.abs(t_client - self._u)))

    def skew_ppm(self) -> float:
        """Server clock rate minus client clock rate, in parts per million."""
        return self._skew * 1e6

    def skew_interval_ppm(self) -> tuple[float, float]:
        """Hard interval for the true skew implied by the window (and the prior)."""
        return self._skew_lo * 1e6, self._skew_hi * 1e6

    def rtt_min(self) -> float:
        return min((e.rtt for e in self._ex), default=math.inf)

    def to_server_time(self, t_client: float) -> float:
        return t_client + self.offset_at(t_client)

    def to_client_time(self, t_server: float) -> float:
        # Invert t_s = t_c + theta0 + skew * (t_c - t_ref).
        return (t_server - self._theta0 + self._skew * self._t_ref) / (1.0 + self._skew)

    def snapshot(self, t_client: float | None = None) -> dict:
        """Plain-dict state for status messages and logs (at t_client, default: latest exchange)."""
        if t_client is None and self._ex:
            t_client = self._ex[-1].t_mid
        tc = t_client if t_client is not None else 0.0
        last = self._ex[-1] if self._ex else None
        return {
            "offset": self.offset_at(tc),
            "bound": self.bound(t_client),
            "skew_ppm": self.skew_ppm(),
            "t_client": tc,
            "n_exchanges": self.n_exchanges,
            "n_window": len(self._ex),
            "n_rejected": self.n_rejected,
            "n_steps": self.n_steps,
            "last_step_s": self.last_step["step_s"] if self.last_step else None,
            "pending": len(self._suspects),
            "rtt_min": self.rtt_min(),
            "rtt_last": last.rtt if last else math.inf,
        }
