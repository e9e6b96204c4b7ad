"""Step-indexed blocks of the teleoperation loop and the offline simulator that composes them.

One sampling period n (every block, every process):
  operator: takes the slave sample of state n - d_sm (F_e felt = F_e(n - d_sm)),
            u_m(n) = F_h(n) - F_e,felt(n), integrates (1) to n+1, emits the master sample of state n+1
            carrying (x_m, v_m)(n+1) and the inputs of step n (F_h(n), F_e,felt(n)).
  slave:    takes the master sample of state n - d_ms, F_e(n) from (3), control u_s(n),
            integrates (4) to n+1, emits the slave sample of state n+1 carrying (x_s, v_s, F_e)(n+1), u_s(n).
The distributed processes run these very blocks; only the delay lines are replaced by the network.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import controllers, human
from .controllers.base import SlaveHalf, Spec
from .dgpc import NO_LIMITS, ActuatorLimits, StepOut
from .models import DiscreteMech, PlantParams, environment_force
from .scenario import Scenario
from .supervisor import STATE_CODE, OperatorSide, SlaveSide

MS_WIDTH = 4  # master sample: x_m, v_m, F_h(prev step), F_e felt(prev step); then the controller's extras
SS_WIDTH = 4  # slave sample: x_s, v_s, F_e, u_s(prev step); then the controller's extras


class MasterStation:
    """Master device (1) under the operator force, feeling the environment force."""

    def __init__(self, params: PlantParams, Ts: float):
        self.model = DiscreteMech.from_params(params.master, Ts)
        self.X = np.zeros(2)

    def step(self, F_h: float, F_e_felt: float) -> np.ndarray:
        self.X = self.model.step(self.X, F_h - F_e_felt)
        return np.array([self.X[0], self.X[1], F_h, F_e_felt])


class SlavePlant:
    """Global slave (4); F_e from (3)."""

    def __init__(self, params: PlantParams, Ts: float):
        self.params = params
        self.model = DiscreteMech.from_params(params.global_slave, Ts)
        self.X = np.zeros(2)

    @property
    def F_e(self) -> float:
        return environment_force(self.params.env, self.X[0], self.X[1])

    def step(self, u_s: float) -> np.ndarray:
        self.X = self.model.step(self.X, u_s)
        return np.array([self.X[0], self.X[1], self.F_e, u_s])


def controller_spec(scen: Scenario) -> Spec:
    """The scenario's bilateral scheme (controllers/: the registry)."""
    return controllers.spec(scen.controller)


def make_controller(scen: Scenario, limits: ActuatorLimits | None = None) -> SlaveHalf:
    """The scenario's slave half with its actuator limits (limits=NO_LIMITS for the pole analysis).
    With the supervisor disabled the design before it is reproduced: no limits, pushed history."""
    if limits is None:
        limits = scen.limits if scen.supervisor.enabled else NO_LIMITS
    return controller_spec(scen).make_slave(scen, limits)


def make_adaptive_controller(scen: Scenario, limits: ActuatorLimits | None = None, clock=None):
    """[playout] h = "auto": the DGPC designed for every d in [h_min, h_max] / Ts, starting at the
    scenario's m->s playout delay (controllers/dgpc_ctl.AdaptiveDGPC). clock: times the designs."""
    from .controllers.dgpc_ctl import AdaptiveDGPC, adaptive_designs

    p = scen.playout
    designs, ms = adaptive_designs(scen, range(scen.samples(p.h_min), scen.samples(p.h_max) + 1), clock)
    return AdaptiveDGPC(designs, scen.playout_d("ms"), scen.limits if limits is None else limits, ms)


def make_slave_side(scen: Scenario, d: int, d_sm: int, limits: ActuatorLimits | None = None,
                    clock=None) -> SlaveSide:
    if scen.playout.auto:
        side = SlaveSide(make_adaptive_controller(scen, limits, clock), scen.model, scen.Ts, d, d_sm, scen.supervisor)
        side.retime(d, d_sm, reserve=2 * scen.samples(scen.playout.h_max) + 2)
        return side
    return SlaveSide(make_controller(scen, limits), scen.model, scen.Ts, d, d_sm, scen.supervisor)


def make_operator_side(scen: Scenario) -> OperatorSide:
    return OperatorSide(scen.model, scen.Ts, scen.supervisor, controller_spec(scen).make_operator(scen))


class Loop:
    """The whole teleoperation loop: the offline simulator.

    links=None: constant delay lines (the paper's FIFO; registers, so the loop is a linear map).
    links={"ms": ..., "sm": ...} (link.ImpairedLink): what the channel and the step-indexed playout
    do to each direction. Both ends always go through their supervisor (supervisor.py), exactly as
    the distributed processes do."""

    def __init__(self, scen: Scenario, links: dict | None = None, limits: ActuatorLimits | None = None):
        scen.validate()
        self.scen = scen
        self.d_ms = scen.playout_d("ms")
        self.d_sm = scen.playout_d("sm")
        self.adaptive = None  # [playout] h = "auto": {"ms": adaptive.Direction, "sm": ...}
        if scen.playout.auto:
            if links is None:
                raise ValueError(f"scenario {scen.name!r}: [playout] h = \"auto\" needs a channel (--channel-config): "
                                 "with constant delay lines there is nothing to adapt to")
            from .adaptive import Direction

            self.adaptive = {k: Direction(k, scen.playout, scen.Ts, d) for k, d in (("ms", self.d_ms),
                                                                                    ("sm", self.d_sm))}
            self._last = {"ms": None, "sm": None}
        self.master = MasterStation(scen.plant, scen.Ts)
        self.slave = SlavePlant(scen.plant, scen.Ts)
        self.side = make_slave_side(scen, self.d_ms, self.d_sm, limits)
        self.ctrl = self.side.ctrl
        self.op = make_operator_side(scen)
        self.links = links
        self.n = 0
        spec = controller_spec(scen)
        self.ms_width, self.ss_width = MS_WIDTH + len(spec.ms_ext), SS_WIDTH + len(spec.sm_ext)
        # register of emitted samples, newest first: row 0 = state n (emitted during step n-1)
        self.ms_reg = np.zeros((self.d_ms + 1, self.ms_width))
        # the operator placement needs the slave sample of state n - d_sm - d_ms
        self.ss_reg = np.zeros((self.d_sm + self.d_ms + 1, self.ss_width))
        self.last_slave = None
        self.last_op = None

    def _adaptive_takes(self, n: int) -> tuple:
        """[playout] h = "auto" at tick n: each end's delay manager sees the delays that arrived by
        now and may propose a change (switch tick named ahead, adaptive.Direction); each direction's
        re-timed take (a repeat hands the previous take again); a completed change re-designs the
        slave's DGPC and is an event of the proposing end."""
        A, t = self.adaptive, n * self.scen.Ts
        for name, back in (("ms", "sm"), ("sm", "ms")):
            A[name].observe(n, self.links[name].drain_delays(t), A[back].d)
        out = []
        for name, width in (("ms", self.ms_width), ("sm", self.ss_width)):
            k, repeat, _d, done = A[name].take_index(n)
            if repeat:
                got = (self._last[name], 0)
            elif A[name].retimer.retake:  # a rewinding raise: the late copy of a step missed before
                got = (self.links[name].retake(k, t) if k > 0 else np.zeros(width), 0)
            else:
                got = self.links[name].get(k, t) if k > 0 else (np.zeros(width), 0)
            self._last[name] = got[0]
            A[name].note_take(got[0] is not None)
            if done is not None:
                from .adaptive import change_event

                (self.side if name == "ms" else self.op).sup.events.append(change_event(done, n, self.scen.Ts))
            out.append((got[0], got[1], repeat))
        d_ms, d_sm = A["ms"].d, A["sm"].d
        if (d_ms, d_sm) != (self.side.d, self.side.d_sm):
            self.ctrl.set_d(d_ms)
            self.side.retime(d_ms, d_sm)
        self.d_ms, self.d_sm = d_ms, d_sm
        return out

    def step(self, F_h: float) -> tuple[StepOut, float, float]:
        n = self.n
        F_e = self.slave.F_e
        rep_ms = rep_sm = False
        if self.adaptive is not None:
            (ms, late_ms, rep_ms), (ss, late_sm, rep_sm) = self._adaptive_takes(n)
        elif self.links is None:
            ms, late_ms = self.ms_reg[self.d_ms], 0
            ss, late_sm = self.ss_reg[self.d_sm], 0
        else:
            # k <= 0: the zero initial conditions, known to both ends
            k = n - self.d_ms
            ms, late_ms = self.links["ms"].get(k) if k > 0 else (np.zeros(self.ms_width), 0)
            k = n - self.d_sm
            ss, late_sm = self.links["sm"].get(k) if k > 0 else (np.zeros(self.ss_width), 0)
        ss_old = self.ss_reg[self.d_sm + self.d_ms] if self.adaptive is None else None
        sl = self.side.tick(n, ms, self.slave.X, F_e, ss_old, late=late_ms, repeat=rep_ms)
        opt = self.op.tick(n, ss, late=late_sm, X_m=self.master.X, F_h=F_h, repeat=rep_sm)
        F_e_felt = opt.F_e_felt
        self.master.step(F_h, F_e_felt)
        self.slave.step(sl.u_s)
        new_ms = self.op.sample_out(self.master.X, F_h, F_e_felt).as_array()
        new_ss = self.side.sample_out(self.slave.X, self.slave.F_e, sl.u_s).as_array()
        self.ms_reg[1:] = self.ms_reg[:-1]
        self.ms_reg[0] = new_ms
        self.ss_reg[1:] = self.ss_reg[:-1]
        self.ss_reg[0] = new_ss
        if self.links is not None:
            self.links["ms"].put(n + 1, new_ms)
            self.links["sm"].put(n + 1, new_ss)
        self.n += 1
        self.last_slave, self.last_op = sl, opt
        return StepOut(sl.u_s, sl.w, sl.dw, sl.e, sl.x_m_pred, sl.saturated), F_e, F_e_felt

    # flat state: the loop is linear, so its one-step map with F_h = 0 is a matrix
    def pack(self) -> np.ndarray:
        return np.concatenate([self.master.X, self.slave.X, self.ms_reg.ravel(), self.ss_reg.ravel(),
                               self.ctrl.pack(), self.op.half.pack()])

    def unpack(self, vec: np.ndarray) -> None:
        self.master.X = vec[0:2].copy()
        self.slave.X = vec[2:4].copy()
        i = 4
        n = self.ms_reg.size
        self.ms_reg[:] = vec[i : i + n].reshape(self.ms_reg.shape)
        i += n
        n = self.ss_reg.size
        self.ss_reg[:] = vec[i : i + n].reshape(self.ss_reg.shape)
        i += n
        i += self.ctrl.unpack(vec[i:])
        i += self.op.half.unpack(vec[i:])
        if i != vec.size:
            raise ValueError("state vector size mismatch")


def analysis_loop(scen: Scenario) -> Loop:
    """The loop the pole analysis probes: limits off, and F_h held in the DGPC's prediction. An operator-
    force predictor (force_predict) only filters the operator's F_h, which is exogenous: it feeds the
    loop without being fed by it, so it adds its own poles (lambda, twice: its RLS recursion, < 1) and
    moves none of the loop's; its sums are not in the packed state, so the probes run without it."""
    from dataclasses import replace

    from .adaptive import PlayoutConfig
    from .force_predict import ForcePredictorConfig

    if scen.playout.auto:  # [playout] h = "auto": the loop of the starting h (each h's: adaptive_nominals)
        h_ms, h_sm = scen.playout_d("ms") * scen.Ts, scen.playout_d("sm") * scen.Ts
        scen = replace(scen, playout=PlayoutConfig(), dgpc=replace(scen.dgpc, h=h_ms), delay_ms=h_ms, delay_sm=h_sm,
                       transport_margin=0.0)
    return Loop(replace(scen, force_predictor=ForcePredictorConfig()), limits=NO_LIMITS)


def closed_loop_matrix(scen: Scenario, loop: Loop | None = None) -> np.ndarray:
    """One-step map of the complete loop (master, delays, controller, slave) at F_h = 0, without
    actuator limits (they are the only nonlinearity of a fault-free run, and never act in one).
    Dense, n probes of an n-state (n ~ 16 d): beyond DENSE_MAX use closed_loop_operator.
    loop: a Loop(scen, limits=NO_LIMITS) to reuse (its state is overwritten)."""
    if loop is None:
        loop = analysis_loop(scen)
    n = loop.pack().size
    A = np.zeros((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = 1.0
        loop.unpack(e)
        loop.step(0.0)
        A[:, i] = loop.pack()
    return A


DENSE_MAX = 2000  # states; above this closed_loop_poles is matrix-free (the dense map is n^2 doubles)


def closed_loop_operator(scen: Scenario, steps: int = 1, loop: Loop | None = None):
    """The same map without building it: a scipy LinearOperator whose matvec unpacks the flat state
    into a Loop (F_h = 0, no actuator limits), runs `steps` periods and packs the result, so the
    operator is A^steps. One matvec costs `steps` loop steps and no matrix."""
    from scipy.sparse.linalg import LinearOperator

    if loop is None:
        loop = analysis_loop(scen)
    n = loop.pack().size

    def matvec(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x).reshape(-1)
        if np.iscomplexobj(x):  # the map is real: one run per part
            return matvec(x.real) + 1j * matvec(x.imag)
        loop.unpack(x.astype(float))
        for _ in range(steps):
            loop.step(0.0)
        return loop.pack()

    return LinearOperator((n, n), matvec=matvec, dtype=float)


def leading_poles(scen: Scenario, k: int = 8, steps: int | None = None, tol: float = 1e-12,
                  loop: Loop | None = None) -> np.ndarray:
    """The k largest-magnitude closed-loop poles, matrix-free, largest |z| first.

    ARPACK (scipy.sparse.linalg.eigs, which='LM') on A^p, p = `steps` loop periods per matvec
    (default d / 20, at least 1), then Rayleigh-Ritz with A itself on the Arnoldi vectors: the
    Ritz values are poles of A (p-th roots alone would be ambiguous in phase), and each takes its
    magnitude from the matching eigenvalue mu of A^p, |mu|^(1/p), which ARPACK converges to `tol`.
    The power is what makes d = 1000 affordable: hundreds of delay-line poles then lie within a
    fraction of a percent of the spectral radius, and raising them to the p-th power spreads them
    apart (docs/one-khz.md has the timings with p = 1)."""
    from scipy.sparse.linalg import ArpackNoConvergence, eigs

    if loop is None:
        loop = analysis_loop(scen)
    n = loop.pack().size
    p = steps if steps is not None else max(1, scen.dgpc.d // 20)
    kk = min(k + 2, n - 2)  # two spare: a conjugate pair split at the edge of the k
    v0 = np.ones(n) / np.sqrt(n)  # deterministic start (ARPACK's default is random)
    for ncv in (max(2 * kk + 1, 20), max(6 * kk + 1, 60)):  # a larger Krylov space if the first fails
        try:
            mu, V = eigs(closed_loop_operator(scen, p, loop), k=kk, which="LM", tol=tol, ncv=min(n - 1, ncv),
                         v0=v0, maxiter=max(1000, 10 * n))
            break
        except ArpackNoConvergence:
            continue
    else:
        raise ValueError(f"scenario {scen.name!r}: the closed-loop poles did not converge (ARPACK, {n} states, "
                         f"{p} periods per product); cannot check the tuning")
    Q, _ = np.linalg.qr(V)
    A1 = closed_loop_operator(scen, 1, loop)
    AQ = np.column_stack([A1.matvec(Q[:, i]) for i in range(Q.shape[1])])
    lam = np.linalg.eigvals(Q.conj().T @ AQ)
    for i, z in enumerate(lam):
        dist = np.abs(mu - z ** p)
        j, *rest = np.argsort(dist)
        # an unambiguous match only: the nearest mu clearly nearer than any of another magnitude
        others = [dist[r] for r in rest if abs(abs(mu[r]) - abs(mu[j])) > 1e-12 * abs(mu[j])]
        if abs(z) > 0 and dist[j] <= 1e-3 * abs(mu[j]) and all(o > 10 * dist[j] for o in others):
            lam[i] = z / abs(z) * abs(mu[j]) ** (1.0 / p)
    return lam[np.argsort(-np.abs(lam))][:k]


def closed_loop_poles(scen: Scenario, k: int = 8) -> np.ndarray:
    """Poles of the one-step map at F_h = 0: all of them (dense) when the flat state has at most
    DENSE_MAX entries, else the k largest in magnitude, matrix-free (leading_poles)."""
    loop = analysis_loop(scen)
    if loop.pack().size <= DENSE_MAX:
        return np.linalg.eigvals(closed_loop_matrix(scen, loop))
    return leading_poles(scen, k, loop=loop)


class UnstableTuning(ValueError):
    pass


def check_stability(scen: Scenario, margin: float = 1e-6) -> np.ndarray:
    """Start-up check on the *nominal* loop (true plant = controller model, true delay = design h).
    Refuses a tuning whose closed loop has a pole on or outside the unit circle. Beyond DENSE_MAX
    states (d >~ 120: 1 kHz with h > 0.12 s) the poles are the leading ones, matrix-free: about
    2-4 s at d = 1000 (docs/one-khz.md)."""
    from dataclasses import replace

    nominal = replace(scen, plant=scen.model, delay_ms=scen.dgpc.h, delay_sm=scen.dgpc.h)
    poles = closed_loop_poles(nominal)
    rho = float(np.max(np.abs(poles)))
    if rho >= 1.0 - margin:
        c = scen.dgpc
        raise UnstableTuning(
            f"scenario {scen.name!r}: the nominal closed loop is unstable (largest |pole| = {rho:.4f} >= 1) "
            f"with (Hw, Hp, Hu, R, Q) = ({c.Hw}, {c.Hp}, {c.Hu}, {c.R}, {c.Q}) and scaling {c.scaling!r}; "
            "with scaling 'si' the paper's weights are far too light on the moves: use scaling = 'per-sample' "
            "or retune R / Hp (docs/paper-choices.md, section 3)")
    return poles


@dataclass
class SimResult:
    scen: Scenario
    t: np.ndarray
    traces: dict[str, np.ndarray]
    poles: np.ndarray
    supervisor: dict | None = None
    links: dict | None = None


def adaptive_nominals(scen: Scenario) -> list[Scenario]:
    """The scenarios whose nominal loop the start-up check probes: the scenario itself, or with
    [playout] h = "auto" one per d of [h_min, h_max] (design h = both delays = d Ts, constant)."""
    from dataclasses import replace

    from .adaptive import PlayoutConfig

    if not scen.playout.auto:
        return [scen]
    Ts, p = scen.Ts, scen.playout
    return [replace(scen, playout=PlayoutConfig(), dgpc=replace(scen.dgpc, h=d * Ts), delay_ms=d * Ts,
                    delay_sm=d * Ts, transport_margin=0.0)
            for d in range(scen.samples(p.h_min), scen.samples(p.h_max) + 1)]


def make_links(scen: Scenario, channel: dict, seed: int, changes: dict | None = None) -> dict:
    """ImpairedLinks for both directions, seeded as the channel process seeds them (ms: seed,
    sm: seed + 1); changes: {"ms": [(k, ImpairmentConfig)], ...}, the live changes the channel made."""
    from .link import ImpairedLink

    if scen.dgpc.placement != "slave":
        raise ValueError(f"scenario {scen.name!r}: impairments need placement = 'slave' (the supervisor's "
                         "hold and resume run where the controller sees fresh slave data)")
    ch = changes or {}
    return {"ms": ImpairedLink(channel["ms"], seed, scen.playout_d("ms"), scen.Ts, ch.get("ms", [])),
            "sm": ImpairedLink(channel["sm"], seed + 1, scen.playout_d("sm"), scen.Ts, ch.get("sm", []))}


TRACE_NAMES = ("x_m", "v_m", "x_s", "v_s", "F_h", "F_e", "F_e_felt", "u_s", "w", "dw", "e", "x_m_pred",
               "state", "op_state", "saturated", "concealed", "op_concealed")


def simulate(scen: Scenario, check: bool = True, channel: dict | None = None, seed: int = 1,
             poles: bool = True, changes: dict | None = None) -> SimResult:
    """Run the scenario offline. channel: {"ms": ImpairmentConfig, "sm": ImpairmentConfig} applies the
    channel's seeded impairments (impairments.load_channel_config reads them from a TOML file);
    changes: the live network changes of a console run, by direction (make_links)."""
    if check and controller_spec(scen).design_checked:
        for s in adaptive_nominals(scen):
            check_stability(s)
    links = make_links(scen, channel, seed, changes) if channel is not None else None
    loop = Loop(scen, links)
    N = scen.steps
    t = np.arange(N) * scen.Ts
    oper = human.make(scen, t)  # the force profile, or the arm on an intended motion
    tr = {k: np.empty(N) for k in TRACE_NAMES}
    tr["x_int"] = oper.x_int
    if loop.adaptive is not None:
        tr["h_ms"], tr["h_sm"] = np.empty(N), np.empty(N)
    for n in range(N):
        X_m, X_s = loop.master.X, loop.slave.X
        tr["x_m"][n], tr["v_m"][n] = X_m
        tr["x_s"][n], tr["v_s"][n] = X_s
        F_h = oper.force(n, X_m)
        out, F_e, F_e_felt = loop.step(F_h)
        sl, op = loop.last_slave, loop.last_op
        tr["F_h"][n] = F_h
        tr["F_e"][n] = F_e
        tr["F_e_felt"][n] = F_e_felt
        tr["u_s"][n] = out.u_s
        tr["w"][n] = out.w
        tr["dw"][n] = out.dw
        tr["e"][n] = out.e
        tr["x_m_pred"][n] = out.x_m_pred
        tr["state"][n] = STATE_CODE[sl.state]
        tr["op_state"][n] = STATE_CODE[op.state]
        tr["saturated"][n] = sl.saturated
        tr["concealed"][n] = sl.concealed
        tr["op_concealed"][n] = op.concealed
        if loop.adaptive is not None:
            tr["h_ms"][n], tr["h_sm"][n] = loop.d_ms * scen.Ts, loop.d_sm * scen.Ts
    tr["error"] = tr["x_s"] - tr["x_m"]
    p = closed_loop_poles(scen) if poles else np.array([np.nan])
    sup = {"slave": loop.side.summary(), "operator": loop.op.summary()}
    lk = {k: v.stats() for k, v in links.items()} if links is not None else None
    return SimResult(scen, t, tr, p, sup, lk)
