"""`teleop bench`: cost of one DGPC step (the run-time linear map and the reference predictive form,
at d = 20 and d = 1000) and of one whole paper-1 run (compute only)."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import numpy as np

from ..core.dgpc import DGPC, NO_LIMITS, ActuatorLimits, DGPCDesign
from ..core.scenario import builtin
from ..core.sim import Loop, simulate


def _best(fn, repeat: int) -> tuple[float, float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def _recorded_inputs(scen, steps: int | None = None, limits: ActuatorLimits | None = None
                     ) -> list[tuple[float, ...]]:
    """The controller's inputs over a run of the scenario, as the loop feeds DGPC.step (recorded once):
    replayed into a fresh controller they reproduce the run's controller exactly."""
    loop = Loop(scen, limits=limits)
    rec: list[tuple[float, ...]] = []
    c = loop.ctrl.c
    step = c.step

    def spy(*args, **kw):
        rec.append(tuple(float(a) for a in args[:6]))
        return step(*args, **kw)

    c.step = spy
    n = scen.steps if steps is None else steps
    F = scen.force(np.arange(n) * scen.Ts)
    for k in range(n):
        loop.step(F[k])
    return rec


def dgpc_step_timing(design: DGPCDesign, inputs: list[tuple[float, ...]], repeat: int, batch: int = 100,
                     limits: ActuatorLimits = NO_LIMITS) -> dict:
    """One DGPC step (DGPC.step, float inputs), fast path and reference, on the same input sequence:
    per-step time of batches of `batch` steps, median and best over all batches of `repeat` replays
    (a fresh controller each), and the largest difference of the two paths' commands."""
    out: dict = {}
    u = {}
    for fast in (True, False):
        per_step = []
        for _ in range(repeat):
            ctrl = DGPC(design, limits, fast=fast)
            step = ctrl.step
            for i in range(0, len(inputs) - batch + 1, batch):
                chunk = inputs[i : i + batch]
                t0 = time.perf_counter()
                for row in chunk:
                    step(*row)
                per_step.append((time.perf_counter() - t0) / batch)
            if fast not in u:  # the commands, once, outside the timing
                ctrl = DGPC(design, limits, fast=fast)
                us = [ctrl.step(*row).u_s for row in inputs]
                u[fast] = np.array(us)
        key = "fast_us" if fast else "reference_us"
        out[key] = {"median": float(np.median(per_step)) * 1e6, "best": float(np.min(per_step)) * 1e6}
    scale = float(np.abs(u[False]).max())
    out["speedup"] = out["reference_us"]["median"] / out["fast_us"]["median"]
    out["max_abs_du_s_N"] = float(np.abs(u[True] - u[False]).max())
    out["max_abs_u_s_N"] = scale
    out["steps"] = len(inputs)
    return out


def run(repeat: int = 20) -> dict:
    scen = builtin()["paper-1"]
    design = DGPCDesign(scen.dgpc, scen.model)
    # a 1 kHz design: Ts = 1 ms, h = 1 s (d = 1000), the paper's horizons (for timing, not a tuning;
    # without actuator limits: with these horizons the 1 kHz command slews faster than 40 N/s)
    cfg_1k = replace(scen.dgpc, Ts=0.001, h=1.0, Hw=5, Hp=10, Hu=6)
    t0 = time.perf_counter()
    design_1k = DGPCDesign(cfg_1k, scen.model)
    design_1k_ms = (time.perf_counter() - t0) * 1e3
    step_20 = dgpc_step_timing(design, _recorded_inputs(scen), max(2, repeat // 4), limits=scen.limits)
    scen_1k = replace(scen, dgpc=cfg_1k, duration=3.0)
    step_1k = dgpc_step_timing(design_1k, _recorded_inputs(scen_1k, limits=NO_LIMITS), max(2, repeat // 8))
    loop_steps = scen.steps
    t = np.arange(loop_steps) * scen.Ts
    F = scen.force(t)

    def loop_only() -> None:
        lp = Loop(scen)
        for n in range(loop_steps):
            lp.step(F[n])

    lbest, lmed = _best(loop_only, repeat)
    fbest, fmed = _best(lambda: simulate(scen, check=False), max(3, repeat // 4))
    dbest, dmed = _best(lambda: DGPCDesign(scen.dgpc, scen.model), repeat)
    cbest, _ = _best(lambda: sum(range(1000)), 200)
    return {
        "dgpc_step_us": {"d=20 (paper-1)": step_20, "d=1000 (Ts=1 ms, h=1 s)": step_1k,
                         "what": "DGPC.step with float inputs recorded from a run (paper-1; paper-1 at "
                                 "Ts = 1 ms for 3 s), fast: the linear map (default), reference: the "
                                 "predictive form (25)-(31); median/best per step over batches of 100"},
        "paper1_run_ms": {"best": lbest * 1e3, "median": lmed * 1e3, "steps": loop_steps,
                          "what": "40 s paper-1 loop: master, DGPC, slave, delay lines"},
        "paper1_simulate_with_traces_and_poles_ms": {"best": fbest * 1e3, "median": fmed * 1e3},
        "dgpc_design_ms": {"best": dbest * 1e3, "median": dmed * 1e3, "d=1000": design_1k_ms},
        "python_speed_sum_range_1000_us": cbest * 1e6,
    }


def main(args: argparse.Namespace) -> int:
    if getattr(args, "gaps", False):
        from .faultsweep import report

        return report(args.scenario, args.out, args.step, quiet=getattr(args, "quiet", False))
    if getattr(args, "solvers", False):
        from .bench_solvers import run as run_solvers

        print(json.dumps(run_solvers(args.solver_steps, only=args.case), indent=2))
        return 0
    if getattr(args, "qp", False):
        from .bench_qp import run_qp_bench

        run_qp_bench(quick=args.quick)  # prints its JSON
        return 0
    if getattr(args, "soak", False):
        from .bench_soak import run_soak

        print(json.dumps(run_soak(args.soak_out, args.minutes, args.khz_minutes), indent=2))
        return 0
    if getattr(args, "hostile", False):
        from .bench_hostile import run as run_hostile

        print(json.dumps(run_hostile(), indent=2))
        return 0
    if getattr(args, "transport", False):
        from .bench_transport import run as run_transport

        print(json.dumps(run_transport(args.hops, args.hop_period, args.hop_duration, args.wait_load,
                                       args.max_wait), indent=2))
        return 0
    if getattr(args, "scaling", False):
        from .bench_scaling import run as run_scaling

        print(json.dumps(run_scaling(tuple(args.periods), tuple(args.sessions), args.scaling_duration,
                                     args.role_args.split(), quiet=getattr(args, "quiet", False)), indent=2))
        return 0
    print(json.dumps(run(args.repeat), indent=2))
    return 0
