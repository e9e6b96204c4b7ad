"""A person's hand on the master: the console's virtual coupling (issue 21), pure.

The browser page sends the hand position x_hand (the cursor, a finger, a key-driven or a stick-driven
hand) at its frame rate; the operator tick n takes the newest one and couples it to the master device
(1) through a virtual spring-damper, the arm of shared/core/human.py with the person's hand as x_int:

    F_h(n) = g(n) sat_Fmax( K_c (x_hand(n) - x_m(n)) + B_c (v_hand(n) - v_m(n)) ),

held over the period. The page's samples come at its own rate (60 Hz in a current browser, 20-30 Hz
from a driven or a busy page), beating against the ticks: the newest sample alone makes x_hand a
staircase whose steps, through K_c and B_c, are F_h noise that the DGPC's one-second prediction
amplifies (offline, dgpc-qp on a 0.3 m, 8 s sway: RMS |x_s - x_hand| 0.061 m at 60 Hz and 0.164 m at
30 Hz with the newest sample, against 0.028-0.030 m at every rate with the estimate below; docs/console.md).
So the hand is dead-reckoned to the tick. Each sample carries ts, the page's time of the position it
holds (the pointer event's; a page re-sends an unchanged position with its old ts). Between the last two
positions the ticks saw, v_hand = (x_1 - x_0) / (ts_1 - ts_0), clamped to v_max (0 unless ts_1 - ts_0 is
in (0, 0.25] s: a page clock that jumps, or a forged ts, gives no velocity), and x_hand(n) = x_1 + v_hand
(t_n - t_1), t_1 the arrival of position 1, while t_n - t_1 <= lead_max_s; a hand with no new position
for longer has stopped: x_hand = x_1, v_hand = 0.
g(n) in [0, 1] is the
grasp level: it rises to 1 over grasp_s when the hand takes the handle (no jump when the hand grabs
away from the handle) and falls to 0 over fade_s when it lets go (pointer up, the let-go key, the page
closed or the connection lost), or when no hand sample came for stale_s (a hidden tab sends about
1 per second, so stale_s > 1 s: a background tab keeps its grasp, a frozen one lets go).

What a person is promised (docs/console.md): |F_h| <= F_max always; F_h = 0 within fade_s + Ts of a
let-go or a closed page, and within stale_s + fade_s + Ts of the last hand sample when input just stops.

Stability of the coupled master: K_c = 100 N/m and B_c = 10 N s/m are the arm's defaults; sampled at
the paper's 20 Hz on its 1.5 kg master the coupled poles are at |z| = 0.84 (`coupled_poles`, checked in
tests/test_hand.py, which also checks every built-in scenario's period)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .models import DiscreteMech, MechParams

HELD, FADING, FREE = "held", "fading", "free"
HAND_CODE = {FREE: 0.0, FADING: 1.0, HELD: 2.0}


@dataclass(frozen=True)
class CouplingConfig:
    """Scenario TOML table [console]: the coupling, the hand's limits, the page's rates."""

    K_c: float = 100.0       # N/m
    B_c: float = 10.0        # N s/m
    F_max: float = 20.0      # N: twice the slave's actuator limit, a firm push, never a throw
    grasp_s: float = 0.15    # s: the grasp level's rise
    fade_s: float = 0.5      # s: the grasp level's fall after a let-go
    stale_s: float = 1.5     # s: no hand sample for this long is a let-go (a background tab sends ~1 Hz)
    lead_max_s: float = 0.15  # s: no new position for longer is a hand at rest (a 60 Hz page: 17 ms apart;
    # a browser starved of CPU stalls 100-300 ms, and a shorter horizon then makes the hand jerk)
    fit_s: float = 0.25      # s: the positions the hand's line is fitted through
    v_max: float = 3.0       # m/s: the hand velocity's clamp
    rail_min: float = -1.5   # m: the hand and the handle live on [rail_min, rail_max]
    rail_max: float = 1.5    # m
    key_speed: float = 0.5   # m/s: the arrow keys move the hand this fast

    def validate(self) -> None:
        problems = []
        for k in ("K_c", "B_c", "F_max", "grasp_s", "fade_s", "stale_s", "lead_max_s", "fit_s", "v_max", "key_speed"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                problems.append(f"{k} = {v!r} must be a number >= 0")
        for k in ("F_max", "fade_s", "grasp_s", "v_max", "key_speed"):
            v = getattr(self, k)
            if isinstance(v, int | float) and not isinstance(v, bool) and not v > 0:
                problems.append(f"{k} must be > 0")
        if not (math.isfinite(self.rail_min) and math.isfinite(self.rail_max) and self.rail_min < self.rail_max):
            problems.append(f"rail_min = {self.rail_min!r} must be below rail_max = {self.rail_max!r}")
        if problems:
            raise ValueError("invalid [console]: " + "; ".join(problems))


def coupled_poles(master: MechParams, Ts: float, K_c: float, B_c: float) -> np.ndarray:
    """Poles of the sampled master under the held coupling force F_h(n) = -K_c x_m(n) - B_c v_m(n)
    (the hand still): eig(A_d - B_d [K_c, B_c]) of the ZOH model (1)."""
    m = DiscreteMech.from_params(master, Ts)
    return np.linalg.eigvals(m.Ad - np.outer(m.Bd[:, 0], [K_c, B_c]))


@dataclass(frozen=True, slots=True)
class HandSample:
    """The newest hand position the page sent, as received (t: the receiver's clock)."""

    x: float     # m, on the rail
    t: float     # s: receive time, the operator's monotonic clock
    seq: int     # the page's counter
    ts_ms: float  # the page's Date.now() when it sent it (latency, never control)


@dataclass(frozen=True, slots=True)
class HandTick:
    F_h: float
    x_hand: float  # NaN when no hand holds or fades
    state: str     # HELD, FADING or FREE
    level: float   # the grasp level g(n)
    fresh: bool    # this tick took a hand sample no tick had used before
    moved: bool = False  # ... and it holds a new position (the pointer latency is measured on these)


class Coupling:
    """The hand's state across ticks: call `tick` once per operator tick, with the newest hand
    sample and the time of the last let-go (both from the console's receiver, any thread)."""

    def __init__(self, cfg: CouplingConfig, Ts: float):
        cfg.validate()
        self.cfg, self.Ts = cfg, float(Ts)
        self.level = 0.0
        self.x_prev = math.nan   # the hand position the last tick used (NaN: none)
        self.v_hand = 0.0
        self.seq_used = -1
        self.last_sample: HandSample | None = None  # the last new position a tick saw
        self.t_pos = -math.inf  # its arrival
        self._track: deque[tuple[float, float]] = deque()  # (page time s, x) of the positions of the last fit_s
        self._x1 = math.nan  # the fitted position at the newest one's time
        self.state = FREE
        self.events: list[dict] = []

    def tick(self, n: int, t: float, hand: HandSample | None, letgo_t: float, X_m: np.ndarray) -> HandTick:
        c = self.cfg
        holding = (hand is not None and t - hand.t <= c.stale_s and hand.t > letgo_t)
        fresh = holding and hand is not None and hand.seq != self.seq_used  # a sample this tick uses first
        moved = False
        if holding:
            assert hand is not None
            if fresh:
                self.seq_used = hand.seq
            moved = self._position(hand, fresh, t)
            self.level = self.level + self.Ts / c.grasp_s
            self.level = 1.0 if self.level > 1.0 - 1e-9 else self.level
            self._say(n, HELD, hand, letgo_t, t)
        else:
            self.v_hand = 0.0  # a hand that let go stands still where it last was
            self.last_sample = None
            self._track.clear()
            self.level = self.level - self.Ts / c.fade_s
            self.level = 0.0 if self.level < 1e-9 else self.level  # fade_s / Ts steps exactly, not one more
            self._say(n, FADING if self.level > 0 else FREE, hand, letgo_t, t)
        if self.state == FREE:
            self.x_prev = math.nan
            return HandTick(0.0, math.nan, FREE, 0.0, fresh)
        F = c.K_c * (self.x_prev - float(X_m[0])) + c.B_c * (self.v_hand - float(X_m[1]))
        F = self.level * min(max(F, -c.F_max), c.F_max)
        return HandTick(float(F), self.x_prev, self.state, self.level, fresh, moved)

    def _position(self, hand: HandSample, fresh: bool, t: float) -> bool:
        """x_hand and v_hand at the tick (the dead reckoning of the module docstring); True when the
        sample holds a new position."""
        c, prev = self.cfg, self.last_sample
        moved = fresh and (prev is None or hand.ts_ms != prev.ts_ms or hand.x != prev.x)
        if moved:
            ts = hand.ts_ms * 1e-3
            if self._track and not (math.isfinite(ts) and 0.0 < ts - self._track[-1][0] <= 0.25):
                self._track.clear()  # a page clock that jumps, or a forged ts: start the fit again
            if math.isfinite(ts):
                self._track.append((ts, hand.x))
                while self._track[0][0] < ts - c.fit_s:
                    self._track.popleft()
            self.last_sample, self.t_pos = hand, hand.t
            self._x1, self.v_hand = self._fit(hand.x)
        lead = max(t - self.t_pos, 0.0)
        x1 = self._x1 if self.last_sample is not None else hand.x
        x = x1 + self.v_hand * min(lead, c.lead_max_s)
        if lead > c.lead_max_s:  # no new position for a while: the hand comes to rest where it last was,
            # over another lead_max_s (a snap back would be a force step of K_c v lead_max_s)
            rest = self.last_sample.x if self.last_sample is not None else hand.x
            x += (rest - x) * min(1.0, (lead - c.lead_max_s) / c.lead_max_s)
            self.v_hand = 0.0 if lead >= 2 * c.lead_max_s else self.v_hand
        self.x_prev = min(max(x, c.rail_min), c.rail_max)
        return moved

    def _fit(self, x_last: float) -> tuple[float, float]:
        """The least-squares line through the positions of the last fit_s (page times): its value at the
        newest position's time and its slope (clamped to v_max); (x_last, 0) with fewer than two."""
        if len(self._track) < 2:
            return x_last, 0.0
        ts = np.array([p[0] for p in self._track])
        xs = np.array([p[1] for p in self._track])
        dt = ts - ts[-1]
        dm, xm = dt.mean(), xs.mean()
        var = float(np.sum((dt - dm) ** 2))
        if var <= 0.0:
            return x_last, 0.0
        b = float(np.sum((dt - dm) * (xs - xm)) / var)
        a = xm - b * dm
        return float(a), min(max(b, -self.cfg.v_max), self.cfg.v_max)

    def _say(self, n: int, state: str, hand: HandSample | None, letgo_t: float, t: float) -> None:
        """Record the grasp and the let-go as events (state changes only, with the reason)."""
        if state == self.state:
            return
        if state == HELD:
            self.events.append({"n": n, "kind": "hand_grasp", "text": "the hand took the handle"})
        elif self.state == HELD:
            if hand is not None and letgo_t >= hand.t:
                why = "let go (released, or the page closed or lost its connection)"
            else:
                why = f"no hand sample for {self.cfg.stale_s:g} s (stale input)"
            self.events.append({"n": n, "kind": "hand_letgo",
                                "text": f"the hand let go: {why}; F_h fades to 0 over {self.cfg.fade_s:g} s"})
        elif state == FREE:
            self.events.append({"n": n, "kind": "hand_free", "text": "F_h is 0: no hand on the handle"})
        self.state = state
