"""`teleop bench --solvers`: one DGPC step against the same cost (20) minimised by a solver each step.

What a user would write instead of the DGPC's closed form: every period, build the quadratic of cost
(20) from the free responses and minimise it,

    J(x) = (err - Theta x)' Q (err - Theta x) + R x'x,   err = I_1 - I_2 = ref - ys_free   (20), (27)-(28)
         = 2 (1/2 x' H x + q' x) + const,   H = Theta' Q Theta + R I,   q = -Theta' Q err,

and apply the first move x[0] (receding horizon). The DGPC applies dw = k_dgpc @ err, k_dgpc the first
row of K_opt = H^-1 Theta' Q (29)-(30): the same number, to rounding.

The err vectors are those of a real run: a simulate()-like run of the scenario through sim.Loop with the
controller on its reference path (the predictive form (25)-(31)), whose free responses are recorded at
every step; the same run's DGPC.step inputs are replayed into a fresh controller (default path) for the
DGPC's own time per step. The solvers get the err vector for free: their time is the minimisation only
(q = -Theta'Q err, the solve, x[0]), while the DGPC step includes everything (loading the samples, the
free responses, the move, the inversion, the limits, the register shifts), so the ratios below are lower
bounds on what a solver-based controller would cost.

Unconstrained (the paper's controller):
* OSQP, set up once (P factorised once), then per step `update(q=...)` and a warm-started solve;
* OSQP set up from scratch every step (what a naive loop does);
* scipy.optimize.minimize, BFGS and L-BFGS-B, with the analytic gradient, warm-started at the previous
  solution, gradient tolerance relative to |q|.
Constrained (reported separately): the box the actuator limits put on the first move,
|u_s| <= u_max and |u_s - u_s(n-1)| <= du_max Ts with u_s = M gain (w(n-1) + dw) + B v_hat + K y_hat,
is a box lo <= x[0] <= hi. Minimising a convex quadratic over x[1:] leaves a convex quadratic in x[0],
so the constrained optimum's first move is exactly clip(k_dgpc @ err, lo, hi): what the DGPC applies
with its anti-windup (StepOut.dw). OSQP with that one constraint row, L-BFGS-B with that bound.
(A constrained MPC over the whole horizon is another controller, not compared here.)
"""

from __future__ import annotations

import gc
import os
import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import optimize, sparse

from ..core.dgpc import DGPC, NO_LIMITS, ActuatorLimits, DGPCDesign
from ..core.scenario import Scenario, builtin
from ..core.sim import Loop

OSQP_EPS = 1e-9        # eps_abs = eps_rel
SCIPY_GTOL = 1e-10     # BFGS and L-BFGS-B: |gradient|_inf <= SCIPY_GTOL |q|_inf (ScipySolver)
# first move vs the closed form, relative to the run's largest move: the check's tolerance per method.
# OSQP stops on the dual residual, |Hx + q|_inf <= eps (1 + max(|Hx|, |q|)) with |q| = 1 (normalised),
# which leaves |dx| <= 2 eps / lambda_min(H) against |x| >= 1 / lambda_max(H): eps cond(H) ~ 1e-4 here
# (cond(H) ~ 5e4), reached at d = 1000; BFGS stops on the same kind of test but lands much closer
# (1e-9 unscaled; scaled 1e-6..3e-5, often with "precision loss"); L-BFGS-B's limited memory and line
# search leave ~1e-5.
TOL_REL = {"osqp": 1e-4, "bfgs": 1e-7, "bfgs_scaled": 1e-4, "lbfgsb": 1e-4}


@dataclass
class Trace:
    """One run's DGPC problems: per step the err vector of cost (20), the closed-form first move, the
    box the actuator limits put on it and the move the DGPC applied; and the DGPC.step inputs."""

    name: str
    design: DGPCDesign
    limits: ActuatorLimits
    inputs: list[tuple[float, ...]] = field(default_factory=list)
    err: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    box: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))      # lo, hi of x[0]
    dw_applied: np.ndarray = field(default_factory=lambda: np.zeros(0))    # StepOut.dw (after the limits)
    saturated: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # a limit acted
    e: np.ndarray = field(default_factory=lambda: np.zeros(0))             # the model error of the step
    skipped: int = 0  # steps with a supervisor target or hold (none in a fault-free run)

    @property
    def dw(self) -> np.ndarray:
        """The DGPC's closed form (29)-(30) on the recorded err vectors."""
        return self.err @ self.design.k_dgpc

    def select(self, idx: np.ndarray) -> Trace:
        return replace(self, err=self.err[idx], box=self.box[idx], dw_applied=self.dw_applied[idx],
                       saturated=self.saturated[idx], e=self.e[idx])


def record(scen: Scenario, limits: ActuatorLimits | None = None, steps: int | None = None,
           name: str | None = None) -> Trace:
    """Run the scenario's loop (sim.Loop, as simulate() does) with the controller on its reference path
    and record every step's err = ref - ys_free (DGPC.free_responses), the first move's box and the
    DGPC.step inputs."""
    loop = Loop(scen, limits=limits)
    c = loop.ctrl.c
    if hasattr(type(c), "fast"):
        c.fast = False  # free_responses is the reference path's; the fast path never calls it
    D = c.D
    gs = D.model_params.global_slave
    Mg = gs.M * D.cfg.gain
    lim = c.limits
    du = np.inf if lim.du_max_N_per_s is None else lim.du_max_N_per_s * D.cfg.Ts
    umax = np.inf if lim.u_max_N is None else lim.u_max_N
    tr = Trace(name or scen.name, D, lim)
    errs: list[np.ndarray] = []
    boxes: list[tuple[float, float]] = []
    dws: list[float] = []
    sats: list[bool] = []
    es: list[float] = []
    fr = c.free_responses
    step = c.step

    def spy_free(e: float):
        ys_free, ym_all = fr(e)
        errs.append(ym_all[1:] - ys_free)
        es.append(float(e))
        free = gs.B * c.vhat[0] + gs.K * c.yhat[0]
        wp, up = float(c.wprev[0]), float(c.u_applied)
        lo_u, hi_u = max(up - du, -umax), min(up + du, umax)
        boxes.append(((lo_u - free) / Mg - wp, (hi_u - free) / Mg - wp))
        return ys_free, ym_all

    def spy_step(*args, **kw):
        n0 = len(errs)
        out = step(*args, **kw)
        target = args[6] if len(args) > 6 else kw.get("target")
        if target is not None or len(errs) != n0 + 1:
            del errs[n0:], boxes[n0:], es[n0:]
            tr.skipped += 1
        else:
            tr.inputs.append(tuple(float(a) for a in args[:6]))
            dws.append(out.dw)
            sats.append(bool(out.saturated))
        return out

    c.free_responses = spy_free
    c.step = spy_step
    n = scen.steps if steps is None else steps
    F = scen.force(np.arange(n) * scen.Ts)
    for k in range(n):
        loop.step(F[k])
    tr.err = np.array(errs)
    tr.box = np.array(boxes).reshape(-1, 2)
    tr.dw_applied = np.array(dws)
    tr.saturated = np.array(sats, bool)
    tr.e = np.array(es)
    return tr


# ---- the solvers: each returns x[0] for one err (and optionally the box of x[0]) ---------------------

def _qp(design: DGPCDesign) -> tuple[np.ndarray, np.ndarray]:
    T, c = design.Theta, design.cfg
    ThQ = c.Q * T.T
    H = ThQ @ T + c.R * np.eye(c.Hu)
    return H, ThQ


class OSQPSolver:
    """OSQP on min 1/2 x'Hx + q'x (optionally lo <= x[0] <= hi), set up once; each step updates q (and
    the bounds) and solves warm-started from the previous solution."""

    def __init__(self, design: DGPCDesign, box: bool = False, eps: float = OSQP_EPS, polishing: bool = False,
                 check_termination: int | None = None):
        import osqp

        self.H, self.ThQ = _qp(design)
        n = self.H.shape[0]
        self.box = box
        self.A = sparse.csc_matrix(([1.0], ([0], [0])), shape=(1, n)) if box else sparse.csc_matrix((0, n))
        self.settings = {"eps_abs": eps, "eps_rel": eps, "polishing": polishing, "warm_starting": True,
                         "verbose": False, "max_iter": 1_000_000}
        if check_termination is not None:  # OSQP's default tests convergence every 25 iterations
            self.settings["check_termination"] = check_termination
        self.P = sparse.csc_matrix(np.triu(self.H))
        self.prob = osqp.OSQP()
        m = 1 if box else 0
        t0 = time.perf_counter()
        self.prob.setup(self.P, np.zeros(n), self.A, np.full(m, -np.inf), np.full(m, np.inf), **self.settings)
        self.setup_s = time.perf_counter() - t0
        self.iters: list[int] = []
        self.failed = 0

    def __call__(self, err: np.ndarray, lo: float = -np.inf, hi: float = np.inf) -> float:
        q = -(self.ThQ @ err)
        s = float(np.abs(q).max())  # x = s y: the tolerances become relative to q (exact rescaling)
        if s == 0.0:
            s = 1.0
        if self.box:
            self.prob.update(q=q / s, l=np.array([lo / s]), u=np.array([hi / s]))
        else:
            self.prob.update(q=q / s)
        res = self.prob.solve(raise_error=False)
        self.iters.append(res.info.iter)
        self.failed += res.info.status_val != 1  # 1: solved
        return float(res.x[0]) * s


class OSQPEachStep(OSQPSolver):
    """OSQP set up (scaled and factorised) from scratch every step, then solved cold."""

    def __call__(self, err: np.ndarray, lo: float = -np.inf, hi: float = np.inf) -> float:
        import osqp

        q = -(self.ThQ @ err)
        s = float(np.abs(q).max()) or 1.0
        m = 1 if self.box else 0
        prob = osqp.OSQP()
        prob.setup(self.P, q / s, self.A, np.full(m, lo / s), np.full(m, hi / s), **self.settings)
        res = prob.solve(raise_error=False)
        self.iters.append(res.info.iter)
        self.failed += res.info.status_val != 1
        return float(res.x[0]) * s


class ScipySolver:
    """scipy.optimize.minimize on the same quadratic with its gradient, as a user writes it:
    minimize(fg, x0, jac=True, method=...), x0 = 0 (warm=True: the previous solution), the gradient
    tolerance relative to q (gtol = SCIPY_GTOL |q|_inf: the moves are ~1e-5 at 20 Hz and ~1e-8 at 1 kHz,
    in m/sample^2), L-BFGS-B with ftol = 0 so that only the gradient test stops it, and the box of x[0]
    as its bound. scaled=True solves the same problem scaled by two scalars, exactly: x = s y with
    s = |q|_inf / h, h = max diag(H), i.e. min 1/2 y'(H/h)y + (q/|q|_inf)'y. Unscaled, BFGS stops with
    "precision loss" on the 300-move paper-1-1khz problem (R = 3.9e9, |H| ~ 1e14) a few % off; scaled
    it gets there in ~20 iterations. (A diagonal, Jacobi, scaling raises the condition number here.)"""

    def __init__(self, design: DGPCDesign, method: str = "BFGS", box: bool = False,
                 gtol: float = SCIPY_GTOL, warm: bool = False, scaled: bool = False):
        self.H, self.ThQ = _qp(design)
        self.h = float(np.diag(self.H).max()) if scaled else 1.0
        self.Hs = self.H / self.h
        self.n = self.H.shape[0]
        self.method, self.box, self.gtol, self.warm, self.scaled = method, box, gtol, warm, scaled
        self.x = np.zeros(self.n)
        self.setup_s = 0.0
        self.iters: list[int] = []
        self.failed = 0

    def __call__(self, err: np.ndarray, lo: float = -np.inf, hi: float = np.inf) -> float:
        Hs = self.Hs
        q = -(self.ThQ @ err)
        qn = max(float(np.abs(q).max()), 1e-300)
        if self.scaled:
            qs, s = q / qn, qn / self.h
        else:
            qs, s = q, 1.0

        def fg(y: np.ndarray) -> tuple[float, np.ndarray]:
            Hy = Hs @ y
            return 0.5 * float(y @ Hy) + float(qs @ y), Hy + qs

        gtol = self.gtol * (1.0 if self.scaled else qn)
        y0 = self.x / s if self.warm else np.zeros(self.n)
        if self.method == "BFGS":
            res = optimize.minimize(fg, y0, jac=True, method="BFGS", options={"gtol": gtol, "maxiter": 100 * self.n})
        else:
            bounds = None
            if self.box:
                bounds = [(lo / s, hi / s)] + [(None, None)] * (self.n - 1)
                y0[0] = min(max(y0[0], lo / s), hi / s)
            opts = {"gtol": gtol, "ftol": 0.0, "maxiter": 100 * self.n, "maxcor": 20}
            res = optimize.minimize(fg, y0, jac=True, method="L-BFGS-B", bounds=bounds, options=opts)
        self.iters.append(int(res.nit))
        # "precision loss" / "ABNORMAL" when the line search cannot improve on a point already at
        # rounding: counted here, but the answer's check is what decides
        self.failed += not res.success
        self.x = res.x * s
        return float(self.x[0])


def blas_threads(n: int | None = None) -> dict[str, int]:
    """The OpenBLAS thread counts of the libraries loaded (numpy's and scipy's own copies), set to n
    first if given (what threadpoolctl does, by the libraries' own calls). On this 2-core machine,
    shared and loaded, 2 BLAS threads make scipy's L-BFGS-B ~100x slower (its small LAPACK calls
    wait for a busy core), so the benchmark runs single-threaded: every method, the DGPC too."""
    import ctypes

    out: dict[str, int] = {}
    try:
        with open("/proc/self/maps") as f:
            libs = sorted({ln.split()[-1] for ln in f if "openblas" in ln.lower() and ln.rstrip().endswith(".so")})
    except OSError:
        return out
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for pre, suf in (("scipy_openblas", "64_"), ("scipy_openblas", ""), ("openblas", "64_"), ("openblas", "")):
            get = getattr(lib, f"{pre}_get_num_threads{suf}", None)
            put = getattr(lib, f"{pre}_set_num_threads{suf}", None)
            if get is None or put is None:
                continue
            if n is not None:
                put(ctypes.c_int(n))
            out[os.path.basename(path)] = int(get())
            break
    return out


# ---- timing ------------------------------------------------------------------------------------------

def _stats_us(t: np.ndarray) -> dict:
    return {"median": float(np.median(t)) * 1e6, "p99": float(np.percentile(t, 99)) * 1e6,
            "min": float(np.min(t)) * 1e6}


def _timer_overhead_s() -> float:
    pc = time.perf_counter
    t = np.empty(2000)
    for i in range(t.size):
        t0 = pc()
        t[i] = pc() - t0
    return float(np.median(t))


def dgpc_step_times(trace: Trace, repeat: int = 5) -> np.ndarray:
    """Per-step time (s) of DGPC.step (default path) replaying the run's inputs, repeat replays, each
    step timed on its own (the timer's own cost, about 0.1 us, is included)."""
    pc = time.perf_counter
    out = []
    for _ in range(repeat):
        step = DGPC(trace.design, trace.limits).step
        t = np.empty(len(trace.inputs))
        for i, row in enumerate(trace.inputs):
            t0 = pc()
            step(*row)
            t[i] = pc() - t0
        out.append(t)
    return np.concatenate(out)


def closed_form_times(trace: Trace, repeat: int = 5) -> np.ndarray:
    """k_dgpc @ err alone (numpy), per step: the part of the DGPC step the solvers replace."""
    pc = time.perf_counter
    k = trace.design.k_dgpc
    rows = list(trace.err)
    out = []
    for _ in range(repeat):
        t = np.empty(len(rows))
        for i, e in enumerate(rows):
            t0 = pc()
            float(k @ e)
            t[i] = pc() - t0
        out.append(t)
    return np.concatenate(out)


def run_solver(solver, trace: Trace, box: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """x[0] and the time (s) per step of a solver over the trace's err vectors."""
    pc = time.perf_counter
    x = np.empty(len(trace.err))
    t = np.empty(len(trace.err))
    for i, e in enumerate(trace.err):
        lo, hi = trace.box[i] if box else (-np.inf, np.inf)
        t0 = pc()
        x[i] = solver(e, lo, hi)
        t[i] = pc() - t0
    return x, t


def check(x: np.ndarray, ref: np.ndarray) -> dict:
    scale = max(float(np.abs(ref).max()), 1e-300)
    err = np.abs(x - ref)
    return {"max_abs_diff": float(err.max()), "max_rel_diff": float(err.max() / scale),
            "scale_max_abs_dw": scale}


SOLVERS = {
    # name: (factory, box, tolerance key)
    "osqp (setup once, update q, warm)": (lambda D: OSQPSolver(D), False, "osqp"),
    "osqp (setup once, warm, convergence tested every iteration)":
        (lambda D: OSQPSolver(D, check_termination=1), False, "osqp"),
    "osqp (setup every step)": (lambda D: OSQPEachStep(D), False, "osqp"),
    "scipy BFGS": (lambda D: ScipySolver(D, "BFGS"), False, "bfgs"),
    "scipy BFGS (scaled)": (lambda D: ScipySolver(D, "BFGS", scaled=True), False, "bfgs_scaled"),
    "scipy L-BFGS-B": (lambda D: ScipySolver(D, "L-BFGS-B"), False, "lbfgsb"),
}
SOLVERS_BOX = {
    "osqp (setup once, update q, l, u, warm)": (lambda D: OSQPSolver(D, box=True), True, "osqp"),
    "scipy L-BFGS-B (bounds)": (lambda D: ScipySolver(D, "L-BFGS-B", box=True), True, "lbfgsb"),
}


def compare(trace: Trace, solvers: dict | None = None, dgpc_us: dict | None = None) -> dict:
    """Each solver over the trace: its first moves checked against the closed form (unconstrained) or
    the DGPC's applied move (box), its time per step, the ratio to the DGPC step."""
    solvers = {**SOLVERS, **SOLVERS_BOX} if solvers is None else solvers
    out = {}
    for name, (make, box, tol_key) in solvers.items():
        s = make(trace.design)
        gc_was = gc.isenabled()
        gc.disable()
        try:
            x, t = run_solver(s, trace, box)
        finally:
            if gc_was:
                gc.enable()
        ref = trace.dw_applied if box else trace.dw
        r = {"time_us": _stats_us(t), **check(x, ref), "tol_rel": TOL_REL[tol_key],
             "iterations_median": float(np.median(s.iters)), "iterations_max": int(np.max(s.iters)),
             "not_converged_status": int(s.failed), "setup_ms": s.setup_s * 1e3,
             "checked_against": "DGPC applied move (clip of the closed form)" if box else "k_dgpc @ err"}
        r["agree"] = bool(r["max_rel_diff"] <= r["tol_rel"])
        if dgpc_us is not None:
            r["ratio_to_dgpc_step"] = {"median": r["time_us"]["median"] / dgpc_us["median"],
                                       "p99": r["time_us"]["p99"] / dgpc_us["p99"]}
        out[name] = r
    return out


# ---- the cases -----------------------------------------------------------------------------------------

def cases() -> list[tuple[str, Scenario, ActuatorLimits | None, float, int]]:
    """(label, scenario, limits, seconds of run recorded, steps given to the solvers) for paper-1 and
    the d = 1000 designs."""
    s = builtin()
    p1 = s["paper-1"]
    out: list[tuple[str, Scenario, ActuatorLimits | None, float, int]] = [
        ("paper-1 (d=20)", p1, None, p1.duration, 800)]
    # the paper's horizons at Ts = 1 ms, h = 1 s (bench.run's d = 1000 design; without actuator limits:
    # with these horizons the 1 kHz command slews faster than 40 N/s)
    cfg_1k = replace(p1.dgpc, Ts=0.001, h=1.0, Hw=5, Hp=10, Hu=6)
    out.append(("d=1000, paper horizons (Hw,Hp,Hu)=(5,10,6)", replace(p1, dgpc=cfg_1k), NO_LIMITS, 6.0, 400))
    if "paper-1-1khz" in s:  # the 1 kHz scenario's own tuning: a 300-move problem
        sk = s["paper-1-1khz"]
        c = sk.dgpc
        out.append((f"paper-1-1khz (d={c.d}, (Hw,Hp,Hu)=({c.Hw},{c.Hp},{c.Hu}))", sk, None, 6.0, 40))
    return out


def bench_case(label: str, scen: Scenario, limits: ActuatorLimits | None, seconds: float,
               max_solver_steps: int = 400, repeat: int = 5) -> dict:
    t0 = time.perf_counter()
    tr = record(scen, limits, round(seconds / scen.Ts), label)
    rec_s = time.perf_counter() - t0
    d_us = _stats_us(dgpc_step_times(tr, repeat))
    cf_us = _stats_us(closed_form_times(tr, repeat))
    # the solvers on steps spread evenly over the part of the run where the loop moves
    moving = np.flatnonzero(np.abs(tr.dw) > 0)
    first = int(moving[0]) if moving.size else 0
    m = len(tr.err) - first
    idx = first + np.unique(np.linspace(0, m - 1, min(m, max_solver_steps)).round().astype(int))
    sub = tr.select(idx)
    c = tr.design.cfg
    active = int(np.sum(tr.saturated[idx]))
    return {
        "design": {"Ts": c.Ts, "d": c.d, "Hw": c.Hw, "Hp": c.Hp, "Hu": c.Hu, "R": c.R, "Q": c.Q,
                   "qp_variables": c.Hu, "cost_rows": len(tr.design.rows),
                   "hessian_cond": float(np.linalg.cond(_qp(tr.design)[0]))},
        "limits": {"u_max_N": tr.limits.u_max_N, "du_max_N_per_s": tr.limits.du_max_N_per_s},
        "run_steps": len(tr.inputs), "solver_steps": len(idx), "solver_steps_from": first,
        "steps_limits_active": active, "steps_skipped_supervisor": tr.skipped, "record_s": rec_s,
        "dgpc_step_us": d_us, "closed_form_only_us": cf_us,
        "unconstrained": compare(sub, SOLVERS, d_us),
        "box_on_first_move": compare(sub, SOLVERS_BOX, d_us),
    }


def run(max_solver_steps: int | None = None, repeat: int = 5, only: str | None = None) -> dict:
    """All cases (only: those whose label contains it); max_solver_steps caps each case's own count."""
    import osqp
    import scipy

    blas = blas_threads(1)
    out = {"what": "one DGPC step vs cost (20) minimised each step by OSQP and scipy.optimize.minimize on the "
                   "same err vectors of a run (shared/commands/bench_solvers.py docstring); times per step in us, "
                   "each step timed alone; ratio = solver / DGPC.step (the DGPC step includes the free "
                   "responses, the solver's time does not)",
           "versions": {"osqp": osqp.__version__, "scipy": scipy.__version__, "numpy": np.__version__},
           "settings": {"osqp_eps_abs_rel": OSQP_EPS, "osqp_polishing": False,
                        "scipy_gtol": f"{SCIPY_GTOL} |q|_inf", "scipy_x0": "0",
                        "osqp_warm_start": "previous solution", "osqp_q_normalised": "q / |q|_inf"},
           "blas_threads": blas, "load_avg_1min_start": os.getloadavg()[0], "timer_overhead_us": _timer_overhead_s() * 1e6,
           "cases": {}}
    for label, scen, limits, seconds, n_solve in cases():
        if only and only not in label:
            continue
        n = n_solve if max_solver_steps is None else min(n_solve, max_solver_steps)
        out["cases"][label] = bench_case(label, scen, limits, seconds, n, repeat)
    out["load_avg_1min_end"] = os.getloadavg()[0]
    return out


__all__ = ["OSQPEachStep", "OSQPSolver", "ScipySolver", "Trace", "bench_case", "check", "compare", "record", "run"]
