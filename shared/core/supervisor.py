"""Supervisors of the two ends of the loop: what each does when samples go missing (pure).

The paper assumes a FIFO that always delivers at the constant delay h. A real network loses
samples, drops out for seconds, or dies. Every period each end knows one fact: whether the sample
it needs for this tick is there. The supervisors turn that fact into a designed behaviour
(docs/safety.md):

  slave     TRACKING --miss--> CONCEALING --(> max_conceal misses)--> HOLD --sample--> RESUMING
               ^                  |  sample                                              |
               +------------------+------------ rejoin and gain return done ------------+
  operator  the same states: CONCEALING predicts the slave's force, HOLD fades the felt force to
            0 within felt_ramp_s, RESUMING ramps it back in.

* CONCEALING: the missing master sample is predicted with the master model (conceal.py, with the
  operator force continuing its trend); the DGPC runs as usual. Its master history is rebuilt from
  each sample's state (dgpc.DGPC._master_sample), so the first real sample after concealed ones
  gives the same prediction as if none was lost.
* HOLD (more than max_conceal missing): the slave stops tracking any extrapolation. The hold law
  (HoldLaw) brakes it to rest with a bounded, damped command and holds it there. The DGPC keeps its
  registers consistent with what really happens (dgpc.DGPC.hold_step: its internal model restarts
  from the measured slave state and is driven by the command applied); the actuator limits apply.
* RESUMING (resume_samples in a row are back): the DGPC takes over without a jump. It is fed a
  virtual master (Rejoin) that starts where the slave is and moves as the master's own free
  motion onto the real one, and it starts with a soft gain (R x resume_R_factor) that a governor
  returns to the paper's gain over at least resume_gain_s, advancing only while |u_s| stays within
  resume_u_budget_N (dgpc.DGPC._governed). TRACKING again when both are done.

Every time is a step index n with the period Ts: no clock here.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from .conceal import MasterConcealer, MasterPredictor, SlaveConcealer
from .controllers.base import OperatorHalf, SlaveHalf
from .models import PlantParams
from .samples import MasterState, SlaveState

TRACKING, CONCEALING, HOLD, RESUMING = "TRACKING", "CONCEALING", "HOLD", "RESUMING"
STATES = (TRACKING, CONCEALING, HOLD, RESUMING)
STATE_CODE = {s: i for i, s in enumerate(STATES)}  # for traces and Rerun


@dataclass(frozen=True)
class SupervisorConfig:
    """Parameters of both supervisors (scenario TOML table [supervisor], docs/safety.md).

    enabled = false gives the design before the supervisor (conceal forever, master history pushed
    as it comes, no actuator limits); it exists only to measure the difference."""

    enabled: bool = True
    max_conceal: int = 3           # missing samples concealed before HOLD (periods)
    hold_omega: float = 2.5        # rad/s: bandwidth of the hold law (stop distance |v| / hold_omega)
    resume_samples: int = 3        # consecutive samples needed to leave HOLD (no flapping on a lossy link)
    resume_R_factor: float = 7e3   # the DGPC resumes with R x this (softer), then returns to R
    resume_gain_s: float = 4.0     # s: fastest return from the soft gain to the paper's
    resume_u_budget_N: float = 4.2  # N: the return advances only while |u_s| stays within this
    felt_ramp_s: float = 0.5       # s: the operator's felt force fades to 0 (and back) within this
    late_memory_s: float = 2.0     # s: late arrivals this recent make a hold "delay beyond h"
    rejoin_tau_s: float = 0.0      # s: > 0 also shrinks the rejoin offset with this time constant (0: off)

    def validate(self) -> None:
        problems = []
        if not isinstance(self.enabled, bool):
            problems.append(f"enabled = {self.enabled!r} must be true or false")
        if isinstance(self.max_conceal, bool) or not isinstance(self.max_conceal, int) or self.max_conceal < 0:
            problems.append(f"max_conceal = {self.max_conceal!r} must be an integer >= 0 (periods)")
        if isinstance(self.resume_samples, bool) or not isinstance(self.resume_samples, int) \
                or self.resume_samples < 1:
            problems.append(f"resume_samples = {self.resume_samples!r} must be an integer >= 1")
        for name in ("hold_omega", "resume_R_factor", "resume_gain_s", "resume_u_budget_N", "felt_ramp_s",
                     "late_memory_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                problems.append(f"{name} = {v!r} must be a number > 0")
        v = self.rejoin_tau_s
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            problems.append(f"rejoin_tau_s = {v!r} must be a number >= 0 (s; 0: the master's own decay only)")
        if problems:
            raise ValueError("invalid [supervisor]: " + "; ".join(problems))


@dataclass(frozen=True)
class HoldLaw:
    """The slave's command in HOLD: brake to rest and hold, bounded and damped, no master in it.

    From the state (x0, v0) at entry the target x* = x0 + v0 / omega is where a first-order stop
    ends; the law u = M a + B_se v + K_se x with a = -2 omega v - omega^2 (x - x*) (the model's own
    inversion, eq. 4) makes x - x* decay as exp(-omega t) from the entry on: no overshoot, stop
    distance |v0| / omega, initial command (M omega - B_se) |v0| + K_se x0 at most. Robust to model
    error: it is a PD about x* with the plant's own damping and stiffness."""

    x_star: float
    omega: float
    M: float
    B: float
    K: float

    @classmethod
    def at_entry(cls, x0: float, v0: float, omega: float, model: PlantParams) -> HoldLaw:
        gs = model.global_slave
        return cls(x0 + v0 / omega, omega, gs.M, gs.B, gs.K)

    def command(self, x: float, v: float) -> float:
        a = -2.0 * self.omega * v - self.omega ** 2 * (x - self.x_star)
        return self.M * a + self.B * v + self.K * x


class Rejoin:
    """The resume offset: a virtual master that starts where the slave is and becomes the master.

    When samples return, the controller is fed the received master sample shifted by delta, a
    master-state offset chosen so that the controller's reference (the master predicted h ahead,
    eq. 26) starts at the slave's own position and velocity: A_m^d delta(n0) = X_s - X_ref. delta then
    moves as the master model's own free motion, delta(n+1) = A_m delta(n), so the offset seen over
    the DGPC's horizon (A_m^(d+j) delta(n)) is exactly the offset it will see at later ticks: the
    controller tracks a master that merely started elsewhere, with the damping of the master itself
    (poles of eq. 1), never a jump. rejoin_tau_s > 0 (off by default) multiplies delta by
    exp(-Ts / tau) each period on top of that: a faster rejoin (the horizon then sees more offset than
    will be applied, the command is larger; docs/adaptive-h.md measures both). The supervisor is TRACKING again once the offset on the reference
    is below 1 mm and 1 mm/s (and the gain is back); the residual decays on, then is dropped."""

    def __init__(self, n0: int, delta0: np.ndarray, A: np.ndarray, d: int, shrink: float = 1.0):
        self.n0 = n0
        self.shrink = shrink  # per period, on top of A (rejoin_tau_s: exp(-Ts / tau); 1: off)
        self.delta = np.asarray(delta0, float).copy()
        self.A = A
        self.Ad_pow = np.linalg.matrix_power(A, d)

    @classmethod
    def plan(cls, n0: int, dx: float, dv: float, master: Any, d: int, shrink: float = 1.0) -> Rejoin:
        A = master.Ad
        delta0 = np.linalg.solve(np.linalg.matrix_power(A, d), np.array([dx, dv]))
        return cls(n0, delta0, A, d, shrink)

    def on_reference(self) -> np.ndarray:
        """The offset on the controller's reference now (position, velocity)."""
        return self.Ad_pow @ self.delta

    def done(self, tol: float = 1e-3) -> bool:
        """Offset on the reference below tol (m and m/s). At 1 mm the supervisor is TRACKING again; the
        residual keeps being applied, decaying as it would (no jump), until it is below 1e-9."""
        r = self.on_reference()
        return abs(r[0]) < tol and abs(r[1]) < tol

    def shift(self, ms: MasterState) -> MasterState:
        return ms._replace(x_m=ms.x_m + float(self.delta[0]), v_m=ms.v_m + float(self.delta[1]))

    def advance(self) -> None:
        self.delta = self.A @ self.delta
        if self.shrink != 1.0:
            self.delta *= self.shrink


def event(n: int, Ts: float, role: str, kind: str, detail: str) -> dict[str, Any]:
    return {"t_s": round(n * Ts, 9), "n": n, "role": role, "kind": kind, "detail": detail}


class LinkSupervisor:
    """The state machine shared by both ends: counts misses, times states, records events."""

    def __init__(self, cfg: SupervisorConfig, Ts: float, role: str):
        cfg.validate()
        self.cfg, self.Ts, self.role = cfg, Ts, role
        self.state = TRACKING
        self.misses = 0
        self.run = 0  # consecutive samples present
        self.last_present: int | None = None
        self.ticks = dict.fromkeys(STATES, 0)
        self.events: list[dict[str, Any]] = []
        self.holds = 0
        self.concealed = 0
        self.resumed_at: int | None = None
        self._late_at: deque[int] = deque(maxlen=64)  # ticks at which late arrivals were seen
        self._delay_said = False  # this hold's "delay beyond h" has been reported

    def _to(self, n: int, new: str, kind: str, detail: str) -> None:
        self.state = new
        self.events.append(event(n, self.Ts, self.role, kind, detail))

    def note_late(self, n: int, count: int = 1) -> None:
        """Samples arrived after their tick (the measured delay exceeded h)."""
        for _ in range(min(count, 8)):
            self._late_at.append(n)

    def late_recently(self, n: int) -> bool:
        """The delay exceeds h persistently: at least resume_samples late arrivals within late_memory_s
        (one stall that makes a single sample late does not label a burst-loss hold)."""
        horizon = self.cfg.late_memory_s / self.Ts
        need = max(2, self.cfg.resume_samples)
        # _late_at is in tick order: `need` of them are recent iff the need-th newest one is (O(1)
        # per tick instead of a scan of up to 64, which every tick of a 1 kHz loop paid)
        return len(self._late_at) >= need and n - self._late_at[-need] <= horizon

    def update(self, n: int, present: bool, peer_alive: bool | None = None) -> str:
        """Advance the state for tick n, given whether this tick's sample is there."""
        cfg = self.cfg
        if present:
            self.misses = 0
            self.run += 1
            self.last_present = n
            if self.state == HOLD and self.run >= cfg.resume_samples:
                self.resumed_at = n
                self._to(n, RESUMING, "hold_left",
                         f"{self.run} samples in a row are back: rejoining the peer's trajectory")
            elif self.state == CONCEALING:
                self.state = RESUMING if self.resumed_at is not None else TRACKING
        else:
            self.misses += 1
            self.run = 0
            if self.state != HOLD:
                if not cfg.enabled or (self.misses <= cfg.max_conceal and peer_alive is not False):
                    self.state = CONCEALING
                    self.concealed += 1
                else:
                    reason = ("delay_beyond_h" if self.late_recently(n)
                              else "peer_lost" if peer_alive is False else "link_lost")
                    last = "none" if self.last_present is None else f"tick {self.last_present}"
                    self.holds += 1
                    self.resumed_at = None
                    self._delay_said = reason == "delay_beyond_h"
                    self._to(n, HOLD, "hold_entered",
                             f"{reason}: {self.misses} samples missing (last one at {last})")
            elif self.late_recently(n) and not self._delay_said:
                self._delay_said = True
                self.events.append(event(n, self.Ts, self.role, "delay_beyond_h",
                                         "samples arrive after their tick: the delay exceeds h"))
        self.ticks[self.state] += 1
        return self.state

    def resume_done(self, n: int) -> None:
        self.resumed_at = None
        self._to(n, TRACKING, "resumed", "tracking the peer again")

    def summary(self) -> dict[str, Any]:
        return {"state": self.state, "time_in_state_s": {s: c * self.Ts for s, c in self.ticks.items()},
                "holds": self.holds, "concealed": self.concealed, "events": list(self.events)}


@dataclass
class SlaveTick:
    u_s: float
    w: float
    dw: float
    e: float
    x_m_pred: float       # the reference the controller tracked at n (master prediction or plan)
    state: str
    concealed: bool
    saturated: bool
    ms: MasterState       # the master sample used (received or concealed)


class SlaveSide:
    """Everything the slave does in one period besides simulating the robot: supervise, conceal or
    use the master sample, choose the reference, run the controller. The offline simulator and the
    slave process both call tick(); that is what makes them the same system."""

    def __init__(self, controller: SlaveHalf, model: PlantParams, Ts: float, d: int, d_sm: int,
                 cfg: SupervisorConfig):
        self.ctrl = controller
        self.model = model
        self.Ts, self.d, self.d_sm = Ts, d, d_sm
        self.cfg = cfg
        self.sup = LinkSupervisor(cfg, Ts, "slave")
        self.conceal = MasterConcealer(model, Ts)
        self.R = float(controller.move_weight)  # a predictive half's move weight (0: none)
        self.pred = MasterPredictor(model, Ts, d)
        self._fe: deque[float] = deque([0.0] * (d + d_sm + 2), maxlen=d + d_sm + 2)  # F_e(n-1), F_e(n-2), ...
        self.hold: HoldLaw | None = None
        self.blend: Rejoin | None = None

        self.saturated_steps = 0
        self.u_prev = 0.0
        self._sat_run = 0

    def set_feedback_delay(self, d_sm: int) -> None:
        """The operator's actual playout delay (samples), learnt from the start message before the
        first tick: the F_e felt at the master, used by concealment and the master prediction, is
        F_e(n - d_sm) of that delay, not the scenario's."""
        if any(self._fe):
            raise RuntimeError("set_feedback_delay() after the run began")
        self.d_sm = d_sm
        self._fe = deque([0.0] * (self.d + d_sm + 2), maxlen=self.d + d_sm + 2)

    def retime(self, d: int, d_sm: int, reserve: int = 0) -> None:
        """The playout delays from this tick on (issue 22: an agreed switch of h_ms or h_sm): the
        concealment's felt force, the master prediction and a rejoin in progress use them. reserve:
        keep this many F_e (at least d + d_sm + 2), so that a later, larger d finds its history."""
        need = max(d + d_sm + 2, reserve)
        if need > (self._fe.maxlen or 0):
            self._fe = deque(self._fe, maxlen=need)
        if d != self.d:
            self.pred = MasterPredictor(self.model, self.Ts, d)
            if self.blend is not None:
                self.blend.Ad_pow = np.linalg.matrix_power(self.blend.A, d)
        self.d, self.d_sm = d, d_sm

    def _fe_at(self, n: int, i: int) -> float:
        """F_e(i) from the ring (i < n); zero before the start."""
        back = n - 1 - i
        if i < 0 or back >= len(self._fe):
            return 0.0
        return self._fe[back]

    def _master_now(self, n: int, ms: MasterState) -> np.ndarray:
        """Predicted master state at n from the sample of state n - d (F_h held, felt force known)."""
        k = n - self.d
        felt = np.array([self._fe_at(n, k + c - self.d_sm) for c in range(self.d)])
        return self.pred.predict(ms.X, ms.F_h, felt)

    def tick(self, n: int, sample: MasterState | np.ndarray | None, X_s: np.ndarray, F_e: float,
             ss_old: SlaveState | np.ndarray | None = None, peer_alive: bool | None = None,
             late: int = 0, repeat: bool = False) -> SlaveTick:
        """sample: the master sample due (a vector in MasterState's order will do), None when missing;
        ss_old: the slave sample the operator placement's controller sees; repeat: the sample is the
        previous tick's again (a larger playout delay: the slave waits), not a new one."""
        sup, cfg = self.sup, self.cfg
        if ss_old is not None:
            ss_old = SlaveState.of(ss_old)
        if late:
            sup.note_late(n, late)
        prev = sup.state
        state = sup.update(n, sample is not None, peer_alive)
        if repeat:  # the previous tick's sample again, received or concealed: the timeline does not advance
            ms = self.conceal.last
        elif sample is not None:
            ms = self.conceal.use(sample)
        else:  # felt at the master over step k-1: F_e(k-1-d_sm) as this slave sent it
            ms = self.conceal.conceal(self._fe_at(n, n - self.d - 1 - self.d_sm))
        x_s, v_s = float(X_s[0]), float(X_s[1])
        if cfg.enabled and state == HOLD:
            if prev != HOLD:
                self.hold = HoldLaw.at_entry(x_s, v_s, cfg.hold_omega, self.model)
                self.blend = None
            assert self.hold is not None
            out = self.ctrl.hold(n, ms, X_s, F_e, self.hold.command(x_s, v_s))
            x_ref = self.hold.x_star
        else:
            if cfg.enabled and state == RESUMING and prev == HOLD:
                self.blend = self._rejoin(n, ms, x_s, v_s)
                self.hold = None
            if cfg.enabled and state == RESUMING and prev == HOLD and self.R > 0:
                self.ctrl.start_resume(self.R * cfg.resume_R_factor, self.Ts / cfg.resume_gain_s,
                                       cfg.resume_u_budget_N)
            if self.blend is not None and state == RESUMING:
                governed = self.ctrl.resume_progress()
                done = self.blend.done()
                if governed >= 1.0 and done:  # (the residual offset decays on in TRACKING)
                    sup.resume_done(n)
                    state = TRACKING
                    self.ctrl.end_resume()
            if self.blend is not None:
                out = self.ctrl.control(n, self.blend.shift(ms), X_s, F_e, ss_old)
                self.blend.advance()
                if state == TRACKING and self.blend.done(1e-9):
                    self.blend = None
            else:
                out = self.ctrl.control(n, ms, X_s, F_e, ss_old)
            x_ref = out.x_m_pred
        self._fe.appendleft(F_e)
        self.u_prev = out.u_s
        if out.saturated:
            self.saturated_steps += 1
            if self._sat_run == 0:
                sup.events.append(event(n, self.Ts, "slave", "saturation",
                                        f"actuator limit reached (u_s = {out.u_s:.3g} N)"))
            self._sat_run += 1
        else:
            self._sat_run = 0
        return SlaveTick(out.u_s, out.w, out.dw, out.e, x_ref, state, sample is None, out.saturated, ms)

    def sample_out(self, X_next: np.ndarray, F_e_next: float, u_s: float) -> SlaveState:
        """The slave sample of the state just reached: the physics and the controller's extras."""
        return SlaveState(float(X_next[0]), float(X_next[1]), float(F_e_next), float(u_s),
                          self.ctrl.ext(X_next, u_s))

    def _rejoin(self, n: int, ms: MasterState, x_s: float, v_s: float) -> Rejoin:
        """The offset that puts the controller's reference on the slave's state now."""
        if self.ctrl.reference == "prediction":  # the DGPC tracks the master predicted h ahead
            X_ref, d = self._master_now(n, ms), self.d
            # (From tick to tick that reference moves faster than one prediction's own velocity: each
            # sample brings the F_h trend the prediction holds constant. Matching that rate instead
            # makes the DGPC's horizon see the reference recede; measured worse, docs/safety.md.)
            v_ref = float(X_ref[1])
        else:  # a baseline tracks the delayed sample itself
            X_ref, d = ms.X, 0
            v_ref = float(X_ref[1])
        tau = self.cfg.rejoin_tau_s
        shrink = math.exp(-self.Ts / tau) if tau > 0 else 1.0
        return Rejoin.plan(n, x_s - float(X_ref[0]), v_s - v_ref, self.conceal.model, d, shrink)

    def summary(self) -> dict[str, Any]:
        s = self.sup.summary()
        s["saturated_steps"] = self.saturated_steps
        return s


@dataclass
class OperatorTick:
    F_e_felt: float
    state: str
    concealed: bool
    gain: float


class OperatorSide:
    """The operator's end: the felt force F_e(n - d_sm) from the slave sample, concealed for up to
    max_conceal missing samples, then faded to 0 within felt_ramp_s (HOLD), and ramped back in over
    felt_ramp_s when samples return (RESUMING). Never a made-up force from a dead robot."""

    def __init__(self, model: PlantParams, Ts: float, cfg: SupervisorConfig, half: OperatorHalf | None = None):
        self.half = half if half is not None else OperatorHalf()  # what the master feels of the slave
        self.cfg, self.Ts = cfg, Ts
        self.sup = LinkSupervisor(cfg, Ts, "operator")
        self.conceal = SlaveConcealer(model, Ts)
        self.ramp_steps = max(1, round(cfg.felt_ramp_s / Ts))
        self._ramp = self.ramp_steps  # gain = _ramp / ramp_steps, counted in ticks (no float drift)
        self.gain = 1.0
        self._F = 0.0       # force of the last tick before gain (received or concealed)
        self._F_hold = 0.0  # the force that fades out in HOLD

    def tick(self, n: int, sample: SlaveState | np.ndarray | None, peer_alive: bool | None = None,
             late: int = 0, X_m: np.ndarray | None = None, F_h: float | None = None,
             repeat: bool = False) -> OperatorTick:
        """X_m: the master state now (the operator half's flow; a position-force half ignores it);
        F_h: the operator's force over this step, when known before the tick (OperatorHalf.expect_F_h);
        repeat: the previous tick's sample again (a larger playout delay): a missing one is not
        extrapolated a step further."""
        if F_h is not None:
            self.half.expect_F_h(F_h)
        if late:
            self.sup.note_late(n, late)
        prev = self.sup.state
        state = self.sup.update(n, sample is not None, peer_alive)
        if sample is not None:
            F = self.half.force(n, self.conceal.last if repeat else self.conceal.use(sample), True, X_m)
        elif repeat and state != HOLD:
            F = self.half.force(n, self.conceal.last, False, X_m)
        elif state == HOLD:
            if prev != HOLD:
                self._F_hold = self._F
            self.half.hold(n, X_m)
            F = self._F_hold
        else:
            F = self.half.force(n, self.conceal.conceal(), False, X_m)
        self._F = F
        if self.cfg.enabled:
            if state == HOLD:
                self._ramp = max(0, self._ramp - 1)
                self.gain = self._ramp / self.ramp_steps
            elif self._ramp < self.ramp_steps:
                self._ramp += 1
                self.gain = self._ramp / self.ramp_steps
                if self._ramp == self.ramp_steps and state == RESUMING:
                    self.sup.resume_done(n)
                    state = TRACKING
            elif state == RESUMING:
                self.sup.resume_done(n)
                state = TRACKING
        return OperatorTick(self.gain * F, state, sample is None, self.gain)

    def sample_out(self, X_next: np.ndarray, F_h: float, F_felt: float) -> MasterState:
        """The master sample of the state just reached: the physics and the controller's extras."""
        return MasterState(float(X_next[0]), float(X_next[1]), float(F_h), float(F_felt),
                           self.half.ext(X_next, F_h, F_felt))

    def summary(self) -> dict[str, Any]:
        return self.sup.summary()
