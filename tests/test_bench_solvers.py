"""teleop bench --solvers: the solvers a user would pick instead of the DGPC's closed form minimise the
same cost (20) to the same first move, on the err vectors of real runs (shared/commands/bench_solvers.py)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from teleop.shared.commands import bench_solvers as bs
from teleop.shared.core.dgpc import ActuatorLimits
from teleop.shared.core.scenario import builtin


def _trace(name: str, limits: ActuatorLimits | None = None, steps: int = 400, n: int = 36) -> bs.Trace:
    tr = bs.record(builtin()[name], limits, steps)
    assert len(tr.err) == len(tr.inputs) == steps and tr.skipped == 0
    # steps spread over the part of the run where the loop moves (the force starts at 1 s, h = 1 s)
    idx = np.unique(np.linspace(45, steps - 1, n).round().astype(int))
    return tr.select(idx)


@pytest.fixture(scope="module")
def traces() -> dict[str, bs.Trace]:
    return {name: _trace(name) for name in ("paper-1", "model-error-plus")}


def test_trace_is_the_run(traces):
    """The recorded err vectors give the moves the run's controller applied (fault-free: no limit acts),
    and model-error-plus has a model error e != 0 in them."""
    for name, tr in traces.items():
        assert not tr.saturated.any(), name
        scale = np.abs(tr.dw).max()
        assert scale > 0
        assert np.abs(tr.dw - tr.dw_applied).max() <= 1e-12 * scale, name
    assert np.abs(traces["paper-1"].e).max() < 1e-9
    assert np.abs(traces["model-error-plus"].e).max() > 1e-3


@pytest.mark.parametrize("solver", list(bs.SOLVERS))
@pytest.mark.parametrize("name", ["paper-1", "model-error-plus"])
def test_unconstrained_first_move_agrees(traces, name, solver):
    tr = traces[name]
    make, box, tol_key = bs.SOLVERS[solver]
    assert not box
    x, t = bs.run_solver(make(tr.design), tr)
    c = bs.check(x, tr.dw)
    assert c["max_rel_diff"] <= bs.TOL_REL[tol_key], (name, solver, c)
    assert np.all(t > 0)


def test_box_first_move_is_the_clipped_closed_form():
    """With the actuator limits tight enough to act, the QP with the box they put on the first move has
    the first move the DGPC applies (its anti-windup clip of the closed form)."""
    limits = ActuatorLimits(u_max_N=2.0, du_max_N_per_s=4.0)
    tr = bs.record(builtin()["model-error-plus"], limits, 400)
    sat = np.flatnonzero(tr.saturated)
    assert sat.size >= 20
    free = np.flatnonzero(~tr.saturated & (np.arange(len(tr.err)) > 45))
    idx = np.concatenate([sat[:: max(1, sat.size // 24)], free[:: max(1, free.size // 12)]])
    sub = tr.select(idx)
    # the applied move is clip(closed form, box)
    assert np.allclose(sub.dw_applied, np.clip(sub.dw, sub.box[:, 0], sub.box[:, 1]), rtol=0, atol=1e-12 * np.abs(sub.dw).max())
    for solver, (make, box, tol_key) in bs.SOLVERS_BOX.items():
        x, _ = bs.run_solver(make(sub.design), sub, box=True)
        c = bs.check(x, sub.dw_applied)
        assert c["max_rel_diff"] <= bs.TOL_REL[tol_key], (solver, c)


def test_compare_reports_ratio(traces):
    tr = traces["paper-1"].select(np.arange(6))
    out = bs.compare(tr, {"osqp": bs.SOLVERS["osqp (setup once, update q, warm)"]}, {"median": 5.0, "p99": 10.0})
    r = out["osqp"]
    assert r["agree"] and r["ratio_to_dgpc_step"]["median"] > 0 and r["setup_ms"] > 0


def test_d1000_design_agrees():
    """The d = 1000 design with the paper's horizons (tiny moves, ~1e-8 m/sample^2): OSQP and BFGS."""
    label, scen, limits, _, _ = bs.cases()[1]
    tr = bs.record(replace(scen, duration=2.6), limits)
    idx = np.unique(np.linspace(2050, len(tr.err) - 1, 20).round().astype(int))
    sub = tr.select(idx)
    assert np.abs(sub.dw).max() > 0
    for solver in ("osqp (setup once, update q, warm)", "scipy BFGS"):
        make, _, tol_key = bs.SOLVERS[solver]
        x, _ = bs.run_solver(make(sub.design), sub)
        assert bs.check(x, sub.dw)["max_rel_diff"] <= bs.TOL_REL[tol_key], (label, solver)
