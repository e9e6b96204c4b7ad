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

from .conceal import MasterPredictor
from .dgpc import DGPC, NO_LIMITS, ActuatorLimits, DGPCDesign, StepOut
from .models import DiscreteMech, PlantParams, environment_force
from .samples import MasterState, SlaveState
from .scenario import Scenario
from .supervisor import STATE_CODE, OperatorSide, SlaveSide

MS_WIDTH = 4  # master sample: x_m, v_m, F_h(prev step), F_e felt(prev step)
SS_WIDTH = 4  # slave sample: x_s, v_s, F_e, u_s(prev step)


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


class PDController:
    """Baseline: u_s = Kp (x_m(n-d) - x_s) + Kd (v_m(n-d) - v_s)."""

    def __init__(self, Kp: float, Kd: float, limits: ActuatorLimits = NO_LIMITS, Ts: float = 0.05):
        self.Kp, self.Kd = Kp, Kd
        self.limits, self.Ts = limits, Ts
        self.u_prev = 0.0

    def control(self, ms: MasterState, X_s: np.ndarray, F_e: float, ss_old: SlaveState | None,
                target: object = None) -> StepOut:
        u = self.Kp * (ms.x_m - X_s[0]) + self.Kd * (ms.v_m - X_s[1])
        u, sat = self.limits.apply(u, self.u_prev, self.Ts)
        self.u_prev = u
        return StepOut(u_s=u, w=np.nan, dw=np.nan, e=np.nan, x_m_pred=ms.x_m, saturated=sat)

    def hold(self, n: int, ms: MasterState, X_s: np.ndarray, F_e: float, u_cmd: float) -> StepOut:
        u, sat = self.limits.apply(u_cmd, self.u_prev, self.Ts)
        self.u_prev = u
        return StepOut(u_s=u, w=np.nan, dw=np.nan, e=np.nan, x_m_pred=np.nan, saturated=sat)

    def pack(self) -> np.ndarray:
        return np.zeros(0)

    def unpack(self, vec: np.ndarray) -> int:
        return 0


class OpenLoopController:
    """Baseline: the Pi-free open loop (7) alone, u_s = M_s a_m + B_se v_m + K_se x_m at the predicted
    master state h ahead (F_h held, F_e felt from the slave's own force history)."""

    def __init__(self, model: PlantParams, Ts: float, d: int, limits: ActuatorLimits = NO_LIMITS):
        self.pred = MasterPredictor(model, Ts, d)
        self.model = model
        self.d = d
        self.fe = np.zeros(2 * d + 1)  # F_e(n) .. F_e(n-2d)
        self.limits, self.Ts = limits, Ts
        self.u_prev = 0.0

    def control(self, ms: MasterState, X_s: np.ndarray, F_e: float, ss_old: SlaveState | None,
                target: object = None) -> StepOut:
        d = self.d
        self.fe[1:] = self.fe[:-1]
        self.fe[0] = F_e
        felt = self.fe[2 * d : d : -1] if d else np.zeros(0)  # F_e(n-2d .. n-d-1) = felt at m0 .. n-1
        Xp = self.pred.predict(ms.X, ms.F_h, felt)
        m, gs = self.model.master, self.model.global_slave
        a = (ms.F_h - self.fe[d] - m.B * Xp[1] - m.K * Xp[0]) / m.M  # (8) at the predicted state
        u = gs.M * a + gs.B * Xp[1] + gs.K * Xp[0]                   # (7)
        u, sat = self.limits.apply(u, self.u_prev, self.Ts)
        self.u_prev = u
        return StepOut(u_s=u, w=a, dw=np.nan, e=np.nan, x_m_pred=Xp[0], saturated=sat)

    def hold(self, n: int, ms: MasterState, X_s: np.ndarray, F_e: float, u_cmd: float) -> StepOut:
        self.fe[1:] = self.fe[:-1]
        self.fe[0] = F_e
        u, sat = self.limits.apply(u_cmd, self.u_prev, self.Ts)
        self.u_prev = u
        return StepOut(u_s=u, w=np.nan, dw=np.nan, e=np.nan, x_m_pred=np.nan, saturated=sat)

    def pack(self) -> np.ndarray:
        return self.fe.copy()

    def unpack(self, vec: np.ndarray) -> int:
        self.fe[:] = vec[: self.fe.size]
        return self.fe.size


class DGPCController:
    """Adapter of dgpc.DGPC to the loop; the placement decides which slave data it sees."""

    def __init__(self, design: DGPCDesign, limits: ActuatorLimits = NO_LIMITS, rebuild_history: bool = True,
                 force_prediction=None):
        self.c = DGPC(design, limits, rebuild_history, force_prediction=force_prediction)
        self.placement = design.cfg.placement
        self.rows = design.rows

    def control(self, ms: MasterState, X_s: np.ndarray, F_e: float, ss_old: SlaveState | None,
                target: tuple | None = None) -> StepOut:
        if self.placement == "slave":
            return self.c.step(ms.x_m, ms.v_m, ms.F_h, ms.F_e_felt, X_s[0], F_e, target)
        if target is not None:
            raise NotImplementedError("the supervisor's hold/resume targets need placement = 'slave'")
        return self.c.step_operator(ms.x_m, ms.v_m, ms.F_h, ms.F_e_felt, ss_old.x_s, ss_old.v_s)

    def start_resume(self, R_soft: float, alpha_rate: float, u_budget: float) -> None:
        """The supervisor's rejoin: the DGPC resumes with the gain of R_soft and is governed back to
        the paper's (dgpc.DGPC.start_resume)."""
        if getattr(self, "_soft", (None,))[0] != R_soft:
            self._soft = (R_soft, self.c.D.gain_row(R_soft))
        self.c.start_resume(self._soft[1], alpha_rate, u_budget)

    def resume_progress(self) -> float:
        return self.c.alpha

    def end_resume(self) -> None:
        self.c.end_resume()

    def hold(self, n: int, ms: MasterState, X_s: np.ndarray, F_e: float, u_cmd: float) -> StepOut:
        if self.placement != "slave":
            raise NotImplementedError("the supervisor's hold needs placement = 'slave'")
        return self.c.hold_step(ms.x_m, ms.v_m, ms.F_h, ms.F_e_felt, X_s[0], X_s[1], F_e, u_cmd)

    def pack(self) -> np.ndarray:
        return self.c.pack()

    def unpack(self, vec: np.ndarray) -> int:
        return self.c.unpack(vec)


def make_controller(scen: Scenario, limits: ActuatorLimits | None = None):
    """The scenario's controller with its actuator limits (limits=NO_LIMITS for the pole analysis).
    With the supervisor disabled the design before it is reproduced: no limits, pushed history."""
    d = scen.dgpc.d
    legacy = not scen.supervisor.enabled
    if limits is None:
        limits = NO_LIMITS if legacy else scen.limits
    if scen.controller == "pd":
        return PDController(scen.pd.Kp, scen.pd.Kd, limits, scen.Ts)
    if scen.controller == "openloop":
        return OpenLoopController(scen.model, scen.Ts, d, limits)
    from . import force_predict

    design = DGPCDesign(scen.dgpc, scen.model)
    return DGPCController(design, limits, rebuild_history=not legacy,
                          force_prediction=force_predict.make(scen.force_predictor, design))


def make_slave_side(scen: Scenario, d: int, d_sm: int, limits: ActuatorLimits | None = None) -> SlaveSide:
    ctrl = make_controller(scen, limits)
    return SlaveSide(ctrl, scen.model, scen.Ts, d, d_sm, scen.supervisor, getattr(ctrl, "rows", None))


class Loop:
    """The whole teleoperation loop: the offline simulator.

    links=None: constant delay lines (the paper's FIFO; registers, so the loop is a linear map).
    links={"ms": ..., "sm": ...} (link.ImpairedLink): what the channel and the step-indexed playout
    do to each direction. Both ends always go through their supervisor (supervisor.py), exactly as
    the distributed processes do."""

    def __init__(self, scen: Scenario, links: dict | None = None, limits: ActuatorLimits | None = None):
        scen.validate()
        self.scen = scen
        self.d_ms = scen.samples(scen.delay_ms)
        self.d_sm = scen.samples(scen.delay_sm)
        self.master = MasterStation(scen.plant, scen.Ts)
        self.slave = SlavePlant(scen.plant, scen.Ts)
        self.side = make_slave_side(scen, self.d_ms, self.d_sm, limits)
        self.ctrl = self.side.ctrl
        self.op = OperatorSide(scen.model, scen.Ts, scen.supervisor)
        self.links = links
        self.n = 0
        # register of emitted samples, newest first: row 0 = state n (emitted during step n-1)
        self.ms_reg = np.zeros((self.d_ms + 1, MS_WIDTH))
        # the operator placement needs the slave sample of state n - d_sm - d_ms
        self.ss_reg = np.zeros((self.d_sm + self.d_ms + 1, SS_WIDTH))
        self.last_slave = None
        self.last_op = None

    def step(self, F_h: float) -> tuple[StepOut, float, float]:
        n = self.n
        F_e = self.slave.F_e
        if self.links is None:
            ms, late_ms = self.ms_reg[self.d_ms], 0
            ss, late_sm = self.ss_reg[self.d_sm], 0
        else:
            # k <= 0: the zero initial conditions, known to both ends
            k = n - self.d_ms
            ms, late_ms = self.links["ms"].get(k) if k > 0 else (np.zeros(MS_WIDTH), 0)
            k = n - self.d_sm
            ss, late_sm = self.links["sm"].get(k) if k > 0 else (np.zeros(SS_WIDTH), 0)
        sl = self.side.tick(n, ms, self.slave.X, F_e, self.ss_reg[self.d_sm + self.d_ms], late=late_ms)
        opt = self.op.tick(n, ss, late=late_sm)
        F_e_felt = opt.F_e_felt
        new_ms = self.master.step(F_h, F_e_felt)
        new_ss = self.slave.step(sl.u_s)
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
                               self.ctrl.pack()])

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
        if i != vec.size:
            raise ValueError("state vector size mismatch")


def analysis_loop(scen: Scenario) -> Loop:
    """The loop the pole analysis probes: limits off, and F_h held in the DGPC's prediction. An operator-
    force predictor (force_predict) only filters the operator's F_h, which is exogenous: it feeds the
    loop without being fed by it, so it adds its own poles (lambda, twice: its RLS recursion, < 1) and
    moves none of the loop's; its sums are not in the packed state, so the probes run without it."""
    from dataclasses import replace

    from .force_predict import ForcePredictorConfig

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


def make_links(scen: Scenario, channel: dict, seed: int) -> dict:
    """ImpairedLinks for both directions, seeded as the channel process seeds them (ms: seed,
    sm: seed + 1)."""
    from .link import ImpairedLink

    if scen.dgpc.placement != "slave":
        raise ValueError(f"scenario {scen.name!r}: impairments need placement = 'slave' (the supervisor's "
                         "hold and resume run where the controller sees fresh slave data)")
    return {"ms": ImpairedLink(channel["ms"], seed, scen.samples(scen.delay_ms), scen.Ts),
            "sm": ImpairedLink(channel["sm"], seed + 1, scen.samples(scen.delay_sm), scen.Ts)}


TRACE_NAMES = ("x_m", "v_m", "x_s", "v_s", "F_h", "F_e", "F_e_felt", "u_s", "w", "dw", "e", "x_m_pred",
               "state", "op_state", "saturated", "concealed", "op_concealed")


def simulate(scen: Scenario, check: bool = True, channel: dict | None = None, seed: int = 1,
             poles: bool = True) -> SimResult:
    """Run the scenario offline. channel: {"ms": ImpairmentConfig, "sm": ImpairmentConfig} applies the
    channel's seeded impairments (impairments.load_channel_config reads them from a TOML file)."""
    if check and scen.controller == "dgpc":
        check_stability(scen)
    links = make_links(scen, channel, seed) if channel is not None else None
    loop = Loop(scen, links)
    N = scen.steps
    t = np.arange(N) * scen.Ts
    F_h = scen.force(t)
    tr = {k: np.empty(N) for k in TRACE_NAMES}
    for n in range(N):
        X_m, X_s = loop.master.X, loop.slave.X
        tr["x_m"][n], tr["v_m"][n] = X_m
        tr["x_s"][n], tr["v_s"][n] = X_s
        out, F_e, F_e_felt = loop.step(F_h[n])
        sl, op = loop.last_slave, loop.last_op
        tr["F_h"][n] = F_h[n]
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
    tr["error"] = tr["x_s"] - tr["x_m"]
    p = closed_loop_poles(scen) if poles else np.array([np.nan])
    sup = {"slave": loop.side.summary(), "operator": loop.op.summary()}
    lk = {k: v.stats() for k, v in links.items()} if links is not None else None
    return SimResult(scen, t, tr, p, sup, lk)
