"""`teleop compare`: every bilateral scheme on the same wire, offline, side by side (issue 19, item 9).

Matrix: controller x one-way delay {0.02, 0.1, 0.25, 0.5, 1, 2 s} x network {ideal, 10 % loss, jitter
+-20 % of the delay, a 2 s outage} x plant {paper-1, a wall 10x stiffer, slave mass and damping +-50 %}
x operator input {the paper force profile, the arm on the paper's intended motion}. Each case is one
offline run (`teleop sim`'s loop: the supervisor, the playout and the channel's own seeded
impairments), its metrics from core/metrics.bilateral_metrics plus the tracking block, and the
stability of its fault-free loop (the spectral radius where the scheme is linear, the measured growth
of a free run otherwise).

Choices the matrix makes (docs/comparison.md says them too):
  * Ts = 50 ms (the paper's) for every delay that is a multiple of it; 0.02 s is not, so that column
    runs at Ts = 10 ms with the DGPC's horizons x5 and R x 5^6 (the scaling the 1 kHz built-ins use).
  * jitter: uniform +-20 % of the delay; the playout h is the delay + 20 % (rounded up to Ts), so no
    sample is late: jitter costs delay, which is what a constant-h playout does with it.
  * the stiffer wall is known to every controller's model (a task, not a model error); the +-50 %
    slave is not (the model stays nominal, as in the paper's model-error study).
  * the outage: both directions, 2 s from t = 12 s; 10 % loss: Bernoulli, both directions, seed 1."""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..core import controllers
from ..core.impairments import ImpairmentConfig, JitterConfig, LossConfig
from ..core.metrics import bilateral_metrics, tracking_metrics
from ..core.models import MechParams
from ..core.scenario import Scenario, builtin
from ..core.sim import controller_spec, simulate

DELAYS = (0.02, 0.1, 0.25, 0.5, 1.0, 2.0)
NETWORKS = ("ideal", "loss10", "jitter20", "outage2s")
PLANTS = ("paper-1", "wall10x", "slave+50", "slave-50")
INPUTS = ("force", "motion")
QUICK = {"delays": (0.1, 1.0), "networks": ("ideal", "loss10"), "plants": ("paper-1",), "duration": 20.0}
METRICS = ("rms_error_m", "rms_error_delayed_m", "rms_force_error_N", "rms_force_error_delayed_N",
           "rms_F_e_felt_N", "max_abs_u_s_N", "max_abs_F_e_felt_N", "channel_energy_generated_J",
           "rms_master_vs_intended_m", "rms_slave_vs_intended_m", "stability")


@dataclass(frozen=True)
class Case:
    controller: str
    delay: float
    network: str
    plant: str
    input: str
    duration: float = 40.0

    @property
    def key(self) -> str:
        return f"{self.controller}|{self.delay:g}|{self.network}|{self.plant}|{self.input}"


def _timebase(base: Scenario, delay: float) -> Scenario:
    """Ts = 50 ms where the delay is a multiple of it, else 10 ms with the DGPC's horizons x5 (R x 5^6)."""
    if abs(delay / base.Ts - round(delay / base.Ts)) < 1e-9:
        return base
    c, f = base.dgpc, 5
    return replace(base, dgpc=replace(c, Ts=c.Ts / f, Hw=c.Hw * f, Hp=c.Hp * f, Hu=c.Hu * f, R=c.R * f ** 6))


def scenario_of(case: Case) -> tuple[Scenario, dict | None]:
    """The case's scenario (design h = the playout delay) and its channel (None: ideal, constant)."""
    base = _timebase(replace(builtin()["paper-1"], duration=case.duration), case.delay)
    Ts = base.Ts
    h = case.delay if case.network != "jitter20" else math.ceil(round(1.2 * case.delay / Ts, 9)) * Ts
    h = round(round(h / Ts) * Ts, 12)
    scen = replace(base, name=case.key, controller=case.controller, delay_ms=h, delay_sm=h,
                   dgpc=replace(base.dgpc, h=h))
    p = scen.plant
    if case.plant == "wall10x":
        env = MechParams(0.0, p.env.B * 10, p.env.K * 10)
        scen = replace(scen, plant=replace(p, env=env), model=replace(scen.model, env=env))
    elif case.plant in ("slave+50", "slave-50"):
        f = 1.5 if case.plant == "slave+50" else 0.5
        scen = replace(scen, plant=p.scaled_slave(f, f))
    if case.input == "motion":
        scen = replace(scen, operator=replace(scen.operator, model="arm", motion="paper"))
    scen.validate()
    return scen, _channel(case, h)


def _channel(case: Case, h: float) -> dict | None:
    if case.network == "ideal":
        return None
    if case.network == "loss10":
        one = ImpairmentConfig(delay_s=h, loss=LossConfig(kind="bernoulli", p=0.1))
    elif case.network == "jitter20":
        one = ImpairmentConfig(delay_s=case.delay, jitter=JitterConfig(kind="uniform", half_width_s=0.2 * case.delay))
    else:
        one = ImpairmentConfig(delay_s=h, outages=((12.0, 14.0),))
    return {"ms": one, "sm": one}


def stability(scen: Scenario) -> float:
    """Spectral radius of the fault-free loop without limits (linear schemes), else the growth per
    period of a long free run from a random state (placement.growth_rate: the same number for a
    linear loop)."""
    from ..core.placement import growth_rate, spectral_radius

    if controller_spec(scen).linear:
        return spectral_radius(scen)
    return growth_rate(scen, steps=2000, window=800)


def run_case(case: Case) -> dict:
    """One case: its metrics (a dict of floats and the case's labels)."""
    t0 = time.perf_counter()
    scen, channel = scenario_of(case)
    res = simulate(scen, check=False, channel=channel, seed=1, poles=False)
    d_ms, d_sm = scen.samples(scen.delay_ms), scen.samples(scen.delay_sm)
    row: dict = {"controller": case.controller, "delay_s": case.delay, "network": case.network,
                 "plant": case.plant, "input": case.input, "Ts_s": scen.Ts, "h_s": scen.delay_ms}
    row.update({k: v for k, v in tracking_metrics(res.traces, scen.plant, scen.Ts, d_ms).items()
                if k in ("rms_error_m", "max_error_m", "prediction_floor_rms_m")})
    row.update(bilateral_metrics(res.traces, d_ms, d_sm))
    row["rms_x_m_m"] = float(np.sqrt(np.mean(res.traces["x_m"] ** 2)))  # how far the master was let move
    u = res.traces["u_s"]
    row["max_abs_u_s_N"] = float(np.max(np.abs(u)))
    row["max_abs_F_e_felt_N"] = float(np.max(np.abs(res.traces["F_e_felt"])))
    row["hold_s"] = float(res.supervisor["slave"]["time_in_state_s"]["HOLD"]) if res.supervisor else 0.0
    row["stability"] = stability(scen) if case.network == "ideal" and case.input == "force" else float("nan")
    row["seconds"] = time.perf_counter() - t0
    return row


def cases(names: tuple[str, ...], quick: bool) -> list[Case]:
    q = QUICK if quick else {"delays": DELAYS, "networks": NETWORKS, "plants": PLANTS, "duration": 40.0}
    return [Case(c, d, n, p, i, q["duration"]) for c in names for d in q["delays"] for n in q["networks"]
            for p in q["plants"] for i in INPUTS]


def run_matrix(names: tuple[str, ...], quick: bool, workers: int, quiet: bool = False) -> list[dict]:
    """Every case, in order; a bar counting cases on a terminal unless ``quiet`` (shared/views/progress.py)."""
    from ..views.progress import progress

    todo = cases(names, quick)
    if workers <= 1:
        return [run_case(c) for c in progress(todo, desc="teleop compare", quiet=quiet, unit="case")]
    with ProcessPoolExecutor(workers) as pool:
        return list(progress(pool.map(run_case, todo, chunksize=4), total=len(todo), desc="teleop compare",
                             quiet=quiet, unit="case"))


def write_csv(rows: list[dict], path: Path) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, keys)
        w.writeheader()
        w.writerows(rows)


def _series(rows: list[dict], name: str, inp: str, metric: str) -> list[tuple[float, float]]:
    return sorted((r["delay_s"], r.get(metric, math.nan)) for r in rows if r["controller"] == name
                  and r["input"] == inp and r["network"] == "ideal" and r["plant"] == "paper-1")


def figures(rows: list[dict], out: Path) -> list[Path]:
    """One figure per metric: the metric against the delay, one line per controller, a panel per operator
    input that has the metric, on the paper-1 plant over the ideal network (the rest: CSV and tables)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["controller"] for r in rows))
    paths = []
    for metric in METRICS:
        inputs = [i for i in INPUTS if any(math.isfinite(v) for n in names for _, v in _series(rows, n, i, metric))]
        if not inputs:
            continue
        fig, axes = plt.subplots(1, len(inputs), figsize=(5.5 * len(inputs) + 1, 4), sharey=True, squeeze=False)
        for ax, inp in zip(axes[0], inputs, strict=True):
            for name in names:
                pts = _series(rows, name, inp, metric)
                if any(math.isfinite(v) for _, v in pts):
                    ax.plot(*zip(*pts, strict=True), marker="o", label=name)
            ax.set_xscale("log")
            ax.set_xlabel("one-way delay (s)")
            ax.set_title(f"{metric}, {'force profile' if inp == 'force' else 'intended motion (arm)'}", fontsize=10)
            ax.grid(True, alpha=0.3)
        axes[0][0].set_ylabel(metric)
        axes[0][-1].legend(fontsize=8)
        fig.suptitle("paper-1 plant, ideal network (teleop compare)", fontsize=9)
        fig.tight_layout()
        p = out / f"compare_{metric}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    return paths


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.3g}"
    return str(v)


def tables_markdown(rows: list[dict], delays: tuple[float, ...]) -> str:
    """Per operator input and network, paper-1 plant: the headline metrics per controller and delay."""
    names = list(dict.fromkeys(r["controller"] for r in rows))
    by = {(r["controller"], r["delay_s"], r["network"], r["plant"], r["input"]): r for r in rows}
    lines = []
    nets = list(dict.fromkeys(r["network"] for r in rows))
    plants = list(dict.fromkeys(r["plant"] for r in rows))
    for plant in plants:
        for inp in INPUTS:
            for net in nets:
                lines += [f"\n#### {plant}, {net}, {'force profile' if inp == 'force' else 'intended motion'}\n",
                          "| controller | metric | " + " | ".join(f"{d:g} s" for d in delays) + " |",
                          "|---|---|" + "---|" * len(delays)]
                for name in names:
                    for metric in ("rms_error_m", "rms_force_error_N", "max_abs_u_s_N", "channel_energy_generated_J",
                                   *(("rms_slave_vs_intended_m",) if inp == "motion" else ())):
                        vals = [_fmt(by.get((name, d, net, plant, inp), {}).get(metric, math.nan)) for d in delays]
                        lines.append(f"| {name} | {metric} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


BEGIN, END = "<!-- teleop compare: tables begin -->", "<!-- teleop compare: tables end -->"


def write_doc(rows: list[dict], doc: Path, delays: tuple[float, ...], command: str) -> None:
    """docs/comparison.md: the hand-written reading is kept; the tables between the markers are replaced."""
    head = doc.read_text() if doc.exists() else "# The DGPC against the field's controllers\n\n"
    if BEGIN in head:
        head, rest = head.split(BEGIN, 1)
        tail = rest.split(END, 1)[1] if END in rest else ""
    else:
        tail = ""
    body = f"{BEGIN}\n\nGenerated by `{command}`.\n{tables_markdown(rows, delays)}\n{END}"
    doc.write_text(head + body + tail)


def main(args: argparse.Namespace) -> int:
    names = tuple(args.controllers.split(",")) if args.controllers else controllers.NAMES
    for n in names:
        controllers.spec(n)  # an unknown name: one line and exit 2, before any case runs
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = run_matrix(names, args.quick, args.workers or min(2, os.cpu_count() or 1), quiet=getattr(args, "quiet", False))
    wall = time.perf_counter() - t0
    write_csv(rows, out / "compare.csv")
    figs = figures(rows, out)
    delays = QUICK["delays"] if args.quick else DELAYS
    if args.doc is not None:
        write_doc(rows, Path(args.doc), delays, "teleop compare" + (" --quick" if args.quick else ""))
    meta = {"cases": len(rows), "wall_s": wall, "cpu_s_cases": sum(r["seconds"] for r in rows),
            "controllers": list(names), "quick": args.quick}
    (out / "compare.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    print(f"teleop compare: {len(rows)} cases in {wall:.1f} s; wrote {out}/compare.csv, compare.json and "
          f"{len(figs)} figures" + (f"; {args.doc}" if args.doc else ""))
    return 0
