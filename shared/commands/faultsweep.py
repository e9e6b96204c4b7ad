"""Offline gap sweep (`teleop bench --gaps`): every gap length x every start time, before and after.

A gap of L samples in one direction is an outage window of the channel's own impairment model
(impairments.ImpairmentConfig.outages), so the same fault can be replayed distributed with
`teleop run --channel-config`. For each (L, t0) the run is compared with the fault-free one:
  * max |u_s| from the gap's start to the end, against 1.5 x the fault-free max;
  * how far x_s leaves the fault-free envelope [min x_s, max x_s] (bound 5 cm);
  * max |F_e felt| at the operator, against 1.5 x the fault-free max.
"before" is the design without the supervisor (SupervisorConfig(enabled=False): concealment forever,
master history pushed as it comes, no actuator limits); "after" is the scenario as configured.
"""

from __future__ import annotations

import json
from dataclasses import replace
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np

from ..core.impairments import ImpairmentConfig
from ..core.scenario import Scenario, load
from ..core.sim import simulate
from ..core.supervisor import SupervisorConfig

GAPS = (1, 2, 3, 5, 10, 20, 40, 100)


def _gap_channel(scen: Scenario, direction: str, L: int, t0: float) -> dict[str, ImpairmentConfig]:
    Ts = scen.Ts
    # the sample of state k is sent at (k - 1) Ts: a window centred between sends drops exactly L
    win = ((t0 - Ts / 2, t0 + L * Ts - Ts / 2),)
    d_ms, d_sm = scen.channel_delays
    ch = {"ms": ImpairmentConfig(delay_s=d_ms), "sm": ImpairmentConfig(delay_s=d_sm)}
    ch[direction] = replace(ch[direction], outages=win)
    return ch


def _one(job: tuple[Scenario, str, int, float]) -> dict[str, Any]:
    scen, direction, L, t0 = job
    r = simulate(scen, check=False, channel=_gap_channel(scen, direction, L, t0), poles=False)
    i0 = round(t0 / scen.Ts)
    tr = r.traces
    return {"L": L, "t0": t0, "max_u": float(np.max(np.abs(tr["u_s"][i0:]))),
            "x_min": float(tr["x_s"].min()), "x_max": float(tr["x_s"].max()),
            "max_felt": float(np.max(np.abs(tr["F_e_felt"][i0:]))),
            "holds": r.supervisor["slave"]["holds"], "op_holds": r.supervisor["operator"]["holds"]}


def _starts(scen: Scenario, step_s: float) -> np.ndarray:
    return np.arange(step_s, scen.duration - step_s / 2, step_s)


def sweep(scen: Scenario, direction: str = "ms", gaps: tuple[int, ...] = GAPS, step_s: float = 0.5,
          processes: int = 2, bar: Any = None) -> dict[str, Any]:
    """Every gap length x start time in one direction; ``bar`` (shared/views/progress.counter) counts runs."""
    ref = simulate(scen, check=False, poles=False)
    u0 = float(np.max(np.abs(ref.traces["u_s"])))
    f0 = float(np.max(np.abs(ref.traces["F_e_felt"])))
    lo, hi = float(ref.traces["x_s"].min()), float(ref.traces["x_s"].max())
    starts = _starts(scen, step_s)
    jobs = [(scen, direction, L, float(t0)) for L in gaps for t0 in starts]
    rows = []
    with Pool(processes) as pool:
        for r in pool.imap(_one, jobs, chunksize=8):  # in order, as pool.map
            rows.append(r)
            if bar is not None:
                bar.update(1)
    per_L = {}
    for L in gaps:
        rs = [r for r in rows if r["L"] == L]
        wu = max(rs, key=lambda r: r["max_u"])
        wf = max(rs, key=lambda r: r["max_felt"])
        excess = max(max(0.0, r["x_max"] - hi, lo - r["x_min"]) for r in rs)
        per_L[L] = {"worst_max_abs_u_s_N": wu["max_u"], "at_t0_s": wu["t0"], "ratio_u": wu["max_u"] / u0,
                    "worst_envelope_excess_m": excess, "worst_max_abs_F_e_felt_N": wf["max_felt"],
                    "ratio_felt": wf["max_felt"] / f0,
                    "runs_with_hold": sum(r["holds" if direction == "ms" else "op_holds"] > 0 for r in rs),
                    "runs": len(rs)}
    return {"scenario": scen.name, "direction": direction, "fault_free_max_abs_u_s_N": u0,
            "fault_free_max_abs_F_e_felt_N": f0, "fault_free_envelope_m": [lo, hi], "starts": len(starts),
            "per_gap": per_L,
            # a lost master stream must not move the slave; a lost feedback stream must not make up a
            # force (the master then moves as it would without contact, so x_s is reported, not bounded)
            "ok": all(v["ratio_u"] <= 1.5 and v["ratio_felt"] <= 1.5
                      and (direction == "sm" or v["worst_envelope_excess_m"] <= 0.05) for v in per_L.values())}


def run(scenario: str = "paper-1", out: Path | None = None, step_s: float = 0.5,
        gaps: tuple[int, ...] = GAPS, figure: bool = True, quiet: bool = False) -> dict[str, Any]:
    from ..views.progress import counter

    scen = load(scenario)
    before = replace(scen, supervisor=SupervisorConfig(enabled=False))
    doc: dict[str, Any] = {}
    with counter(4 * len(gaps) * len(_starts(scen, step_s)), "teleop bench --gaps", quiet=quiet, unit="run") as bar:
        for direction in ("ms", "sm"):
            doc[direction] = {"after": sweep(scen, direction, gaps, step_s, bar=bar),
                              "before": sweep(before, direction, gaps, step_s, bar=bar)}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "gap_sweep.json").write_text(json.dumps(doc, indent=2) + "\n")
        if figure:
            plot(doc, out / "gap_sweep.png")
    return doc


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    for direction, ax, key, what in (("ms", axes[0], "worst_max_abs_u_s_N", "worst max |u_s| (N)"),
                                     ("ms", axes[1], "worst_envelope_excess_m", "x_s beyond fault-free envelope (m)"),
                                     ("sm", axes[2], "worst_max_abs_F_e_felt_N", "worst max |F_e felt| (N)")):
        for label, style in (("before", "o--"), ("after", "s-")):
            d = doc[direction][label]
            Ls = [int(L) for L in d["per_gap"]]
            ax.plot(Ls, [d["per_gap"][L][key] for L in d["per_gap"]], style, label=label)
        d = doc[direction]["after"]
        if key == "worst_max_abs_u_s_N":
            ax.axhline(1.5 * d["fault_free_max_abs_u_s_N"], color="k", lw=0.8, label="1.5 x fault-free")
        elif key == "worst_max_abs_F_e_felt_N":
            ax.axhline(1.5 * d["fault_free_max_abs_F_e_felt_N"], color="k", lw=0.8, label="1.5 x fault-free")
        else:
            ax.axhline(0.05, color="k", lw=0.8, label="5 cm")
        ax.set_xscale("log")
        if key == "worst_envelope_excess_m":  # zero for most gaps: linear near zero, log beyond 1 cm
            ax.set_yscale("symlog", linthresh=1e-2)
            ax.set_ylim(bottom=0.0)
        else:
            ax.set_yscale("log")
        ax.set_xlabel(f"gap length L (samples lost, {'master->slave' if direction == 'ms' else 'slave->master'})")
        ax.set_title(what)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(f"{doc['ms']['after']['scenario']}: every gap length x every start on a "
                 f"{doc['ms']['after']['starts']}-point grid, before / after the supervisor")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m teleop.shared.commands.faultsweep")
    p.add_argument("--scenario", default="paper-1")
    p.add_argument("--out", type=Path, default=Path("out/gap-sweep"))
    p.add_argument("--step", type=float, default=0.5, help="grid of start times (s)")
    a = p.parse_args()
    return report(a.scenario, a.out, a.step)


def report(scenario: str, out: Path, step: float, quiet: bool = False) -> int:
    """Run the sweep, print the table, write gap_sweep.json and gap_sweep.png; exit 1 if a bound fails."""
    doc = run(scenario, out, step, quiet=quiet)
    for direction in ("ms", "sm"):
        for label in ("before", "after"):
            d = doc[direction][label]
            print(f"{direction} {label}: fault-free max |u_s| {d['fault_free_max_abs_u_s_N']:.2f} N, "
                  f"max |F_e felt| {d['fault_free_max_abs_F_e_felt_N']:.3f} N, bounds ok: {d['ok']}")
            for L, v in d["per_gap"].items():
                print(f"  L={L:>3}: max|u_s| {v['worst_max_abs_u_s_N']:10.2f} N ({v['ratio_u']:7.2f}x, t0 {v['at_t0_s']}) "
                      f"envelope +{100 * v['worst_envelope_excess_m']:8.2f} cm  felt {v['worst_max_abs_F_e_felt_N']:8.3f} N "
                      f"({v['ratio_felt']:.2f}x)  holds in {v['runs_with_hold']}/{v['runs']}")
    print(f"wrote {out}/gap_sweep.json, {out}/gap_sweep.png")
    return 0 if doc["ms"]["after"]["ok"] and doc["sm"]["after"]["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
