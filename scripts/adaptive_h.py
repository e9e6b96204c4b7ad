"""Issue 22: the adaptive playout delay against fixed ones, per delay scenario (docs/adaptive-h.md).

    .venv/bin/python scripts/adaptive_h.py                      # the table (paper-1, 40 s, five traces)
    .venv/bin/python scripts/adaptive_h.py --figure docs/figures/adaptive-h-step-up.png
    .venv/bin/python scripts/adaptive_h.py --only step-up --duration 20 --retime at-once
    .venv/bin/python scripts/adaptive_h.py --write-traces        # regenerate scenarios/adaptive-h/*
    .venv/bin/python scripts/adaptive_h.py --only step-up,hand-over --phases --bound 4.695   # where the RMS comes from
    .venv/bin/python scripts/adaptive_h.py --sup rejoin_tau_s=2  # a [supervisor] setting for every run

For each scenario (a channel config with a per-sample delay trace, both directions, in
scenarios/adaptive-h/), paper-1 runs offline (`teleop sim --channel-config`'s loop) three ways:
h fixed at the run's maximum delay, h fixed at the starting delay (holds when the delay rises past
it), and [playout] h = "auto". The fixed h of a delay D is the smallest that covers it, d = d_req(D)
(delay_manager.DelayManager.d_req, margin 10 ms), and the DGPC is designed for it. Reported: tracking
RMS (x_s - x_m), holds and their reasons, time in HOLD, max |u_s| and its ratio to the fault-free
run (the same h as the start, a constant channel at the starting delay), max |du_s|, the h changes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from teleop.shared.core import scenario as scenario_mod
from teleop.shared.core.adaptive import PlayoutConfig
from teleop.shared.core.delay_manager import DelayManager, DelayManagerConfig
from teleop.shared.core.impairments import load_channel_config, load_trace
from teleop.shared.core.sim import simulate

TRACES = ROOT / "scenarios" / "adaptive-h"
TS = 0.05
N_TRACE = 2000  # lines (sample k uses line k, sent at (k - 1) Ts): 100 s at 20 Hz, no cycling in a 40 s run
SCENARIOS = ("step-up", "step-down", "ramp", "hand-over", "random-walk")
# the emulated delay is the issue's value less this: room for the processes' own transport (as the 1 kHz
# built-ins' transport_margin, docs/timing.md), so that no arrival coincides with a tick and no delay with
# an edge of the delay manager's 10 ms buckets: the offline and the distributed run then see the same
OFF_GRID_S = 0.035


def _profile(name: str, t: np.ndarray) -> np.ndarray:
    """Delay (s) of the sample sent at time t."""
    if name == "step-up":
        return np.where(t < 10.0, 0.1, 0.8)
    if name == "step-down":
        return np.where(t < 10.0, 0.8, 0.1)
    if name == "ramp":
        return 0.2 + 1.3 * np.clip((t - 10.0) / 20.0, 0.0, 1.0)
    if name == "hand-over":
        return np.where(t < 10.0, 0.05, 0.3)  # the 0.5 s outage at 10 s is the channel config's
    if name == "random-walk":
        rng = np.random.default_rng(22)
        walk = np.empty(t.size)
        x = 0.2
        for i in range(t.size):  # a reflected random walk of the base delay in [0.1, 0.6] s, 5 ms/sample
            x += 0.005 * rng.standard_normal()
            x = 0.2 - (x - 0.2) if x < 0.1 else (1.2 - x if x > 0.6 else x)
            walk[i] = x
        return walk + rng.uniform(-0.02, 0.02, t.size)  # +-20 ms jitter per sample
    raise ValueError(name)


def write_traces() -> None:
    TRACES.mkdir(parents=True, exist_ok=True)
    t = (np.arange(N_TRACE) - 1) * TS
    for name in SCENARIOS:
        delays = np.round(np.maximum(0.0, _profile(name, t) - OFF_GRID_S), 6)
        (TRACES / f"{name}.txt").write_text(
            f"# issue 22 delay trace '{name}': line k = delay (s) of the sample of state k, sent at (k - 1) Ts, "
            f"Ts = {TS} s; the issue's delay less {OFF_GRID_S * 1e3:g} ms (scripts/adaptive_h.py --write-traces)\ndelay_s\n" + "\n".join(f"{d:g}" for d in delays) + "\n")
        # the 0.5 s outage: the samples sent in [10.05, 10.5] (edges off the tick grid: no rounding decides)
        outage = "outages = [[10.025, 10.525]]\n" if name == "hand-over" else ""
        (TRACES / f"{name}.toml").write_text(
            f"# issue 22: delay scenario '{name}' on both directions (docs/adaptive-h.md)\n"
            f'[ms]\ntrace_file = "{name}.txt"\n{outage}\n[sm]\ntrace_file = "{name}.txt"\n{outage}')


def fixed_h(delay: float, margin: float = 0.01) -> float:
    """The smallest playout h that covers a delay (d_req with the delay manager's margin)."""
    dm = DelayManager(DelayManagerConfig(margin_s=margin, h_min=0.0), TS, 0)
    return max(1, dm.d_req(delay)) * TS


def trace_delays(name: str, duration: float) -> np.ndarray:
    tr = load_trace(TRACES / f"{name}.txt")
    return np.array([tr.delay(k) for k in range(1, round(duration / TS) + 2)])


def make_scen(h: float, duration: float, playout: PlayoutConfig | None = None):
    s = scenario_mod.load("paper-1")
    s = replace(s, duration=duration, dgpc=replace(s.dgpc, h=h), delay_ms=h, delay_sm=h)
    return replace(s, playout=playout) if playout is not None else s


TUNING: dict = {}  # [playout] overrides (--set key=value)
SUPERVISOR: dict = {}  # [supervisor] overrides of every run (--sup key=value)
PHASES = ((0.0, 10.0), (10.0, 10.25), (10.25, 11.15), (11.15, 13.0), (13.0, 16.0), (16.0, 25.0), (25.0, 1e9))


def run_case(name: str, mode: str, duration: float, retime: str = "stepwise", check: bool = False) -> dict:
    """One run: mode "max", "start" (h fixed) or "auto"; "free" and "freemax" are the fault-free
    references (a constant channel at the starting delay with the start's h, at the maximum delay with
    the maximum's h)."""
    delays = trace_delays(name, duration)
    h_start = fixed_h(float(delays[0]))
    if mode == "auto":
        scen = make_scen(h_start, duration, PlayoutConfig(h="auto", h_min=TS, h_max=2.0, retime=retime, **TUNING))
    else:
        scen = make_scen(fixed_h(float(delays.max())) if mode in ("max", "freemax") else h_start, duration)
    if SUPERVISOR:
        scen = replace(scen, supervisor=replace(scen.supervisor, **SUPERVISOR))
    chan_path = TRACES / f"{name}.toml"
    if mode in ("free", "freemax"):
        level = float(delays[0] if mode == "free" else delays.max())
        channel = {k: replace(c, trace_file=None, outages=(), delay_s=level)
                   for k, c in load_channel_config(chan_path, 0.0, 0.0).items()}
    else:
        channel = load_channel_config(chan_path, 0.0, 0.0)
    t0 = time.perf_counter()
    res = simulate(scen, check=check, channel=channel, seed=1, poles=False)
    return summarize(res, time.perf_counter() - t0)


def summarize(res, wall_s: float) -> dict:
    tr, sup = res.traces, res.supervisor
    events = sorted(sup["slave"]["events"] + sup["operator"]["events"], key=lambda e: e["n"])
    holds = [e for e in sup["slave"]["events"] if e["kind"] == "hold_entered"]
    u = tr["u_s"]
    out = {"rms_m": float(np.sqrt(np.mean(tr["error"] ** 2))), "max_abs_u_s_N": float(np.max(np.abs(u))),
           "max_abs_du_s_N": float(np.max(np.abs(np.diff(u)))), "holds": len(holds),
           "hold_reasons": [e["detail"].split(":")[0] for e in holds],
           "hold_s": sup["slave"]["time_in_state_s"]["HOLD"], "resuming_s": sup["slave"]["time_in_state_s"]["RESUMING"],
           "h_changes": [e for e in events if e["kind"] == "h_changed"], "wall_s": wall_s,
           "error": tr["error"], "x_m": tr["x_m"], "x_s": tr["x_s"], "v_s": tr["v_s"],
           "hold_left_n": [e["n"] for e in sup["slave"]["events"] if e["kind"] == "hold_left"]}
    if "h_ms" in tr:
        out["h_ms"], out["h_sm"] = tr["h_ms"].tolist(), tr["h_sm"].tolist()
    out["h_changes_ms"] = sum(1 for e in out["h_changes"] if e["role"] == "slave")
    out["h_changes_sm"] = sum(1 for e in out["h_changes"] if e["role"] == "operator")
    return out


def table(rows: dict, retime: str) -> str:
    head = ("| scenario | way | h (s) | tracking RMS (m) | holds (reason) | HOLD (s) | RESUMING (s) | max abs u_s (N) "
            "| / fault-free, start h | / fault-free, max h | max abs du_s (N) | h changes ms/sm |")
    lines = [head, "|" + "---|" * 12]
    for name, ways in rows.items():
        free, freemax = ways["free"]["max_abs_u_s_N"], ways["freemax"]["max_abs_u_s_N"]
        for way in ("max", "start", "auto"):
            r = ways[way]
            h = (f"{min(r['h_ms']):.2f}-{max(r['h_ms']):.2f}" if way == "auto" else f"{r['h']:.2f}")
            reasons = ", ".join(sorted(set(r["hold_reasons"]))) or "-"
            lines.append(f"| {name} | {way if way != 'auto' else 'auto (' + retime + ')'} | {h} | {r['rms_m']:.4f} "
                         f"| {r['holds']} ({reasons}) | {r['hold_s']:.2f} | {r['resuming_s']:.2f} "
                         f"| {r['max_abs_u_s_N']:.2f} | {r['max_abs_u_s_N'] / free:.2f} | {r['max_abs_u_s_N'] / freemax:.2f} "
                         f"| {r['max_abs_du_s_N']:.2f} "
                         f"| {r['h_changes_ms']}/{r['h_changes_sm']} |")
    return "\n".join(lines)


def phases(rows: dict) -> str:
    """Where each run's tracking RMS comes from: sum of squared error (m^2) per time span; RMS^2 =
    sum / steps. The spans fit step-up (before the step, the 3 concealed ticks, the hold, the resume)."""
    lines = ["| scenario | way | " + " | ".join(f"{a:g}-{b:g} s" if b < 1e9 else f">= {a:g} s" for a, b in PHASES)
             + " | total (steps) |", "|" + "---|" * (len(PHASES) + 3)]
    for name, ways in rows.items():
        for way in ("max", "auto"):
            err = np.asarray(ways[way]["error"])
            t = np.arange(err.size) * TS
            sums = [float(np.sum(err[(t >= a - 1e-9) & (t < b - 1e-9)] ** 2)) for a, b in PHASES]
            lines.append(f"| {name} | {way} | " + " | ".join(f"{v:.4f}" for v in sums)
                         + f" | {float(np.sum(err ** 2)):.4f} ({err.size}) |")
    return "\n".join(lines)


def catch_up_bound(run: dict, u_max: float) -> tuple[float, float]:
    """The least sum of squared error (m^2) any controller could reach from the end of the run's first
    hold (its slave state then) to the end, with |u_s| <= u_max and the master's whole future known
    (no delay, no rate limit: a relaxation, so a lower bound), and that plus the run's own sum before."""
    from scipy.linalg import expm
    from scipy.optimize import lsq_linear

    n0 = run["hold_left_n"][0]
    gs = scenario_mod.load("paper-1").model.global_slave  # eq. (4): slave and environment
    Ac = np.array([[0.0, 1.0], [-gs.K / gs.M, -gs.B / gs.M]])
    E = expm(np.block([[Ac, np.array([[0.0], [1.0 / gs.M]])], [np.zeros((1, 3))]]) * TS)
    Ad, bd = E[:2, :2], E[:2, 2]
    x_m = np.asarray(run["x_m"])[n0:]
    N = x_m.size
    X, free, h = np.array([run["x_s"][n0], run["v_s"][n0]]), np.empty(N), np.zeros(N)
    for i in range(N):  # free response, and the impulse response h[i] of x_s(n0 + i) to u(n0)
        free[i], X = X[0], Ad @ X
    q = bd.copy()
    for i in range(1, N):
        h[i], q = q[0], Ad @ q
    G = np.zeros((N, N))
    for j in range(N):
        G[j + 1:, j] = h[1:N - j]
    sol = lsq_linear(G, x_m - free, bounds=(-u_max, u_max))
    after = float(np.sum((free + G @ sol.x - x_m) ** 2))
    return after, after + float(np.sum(np.asarray(run["error"])[:n0] ** 2))


def figure(run: dict, name: str, duration: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    delays = trace_delays(name, duration)[:-1]
    t = np.arange(delays.size) * TS
    fig, ax = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    ax[0].plot(t, delays, label="one-way delay (trace, by send time)", color="0.5")
    ax[0].step(t, run["auto"]["h_ms"][: t.size], where="post", label="h_ms (auto)")
    ax[0].axhline(run["max"]["h"], ls="--", lw=0.8, color="C2", label="h fixed at the maximum")
    ax[0].axhline(run["start"]["h"], ls=":", lw=0.8, color="C3", label="h fixed at the start")
    ax[0].set_ylabel("s")
    ax[0].legend(loc="center right", fontsize=8)
    for way, c in (("max", "C2"), ("start", "C3"), ("auto", "C0")):
        ax[1].plot(t, np.asarray(run[way]["error"])[: t.size], color=c, lw=0.9,
                   label=f"{way}: RMS {run[way]['rms_m']:.3f} m")
    ax[1].set_ylabel("x_s - x_m (m)")
    ax[1].set_xlabel("t (s)")
    ax[1].legend(loc="lower right", fontsize=8)
    ax[0].set_title(f"paper-1, delay trace '{name}': delay, h and tracking error")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--only", default=",".join(SCENARIOS), help="comma-separated scenarios")
    p.add_argument("--duration", type=float, default=40.0)
    p.add_argument("--retime", default="stepwise", choices=("stepwise", "at-once"))
    p.add_argument("--json", type=Path, default=None, help="write every number here")
    p.add_argument("--figure", type=Path, default=None, help="the step-up figure (PNG)")
    p.add_argument("--write-traces", action="store_true")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a [playout] parameter of the auto runs (e.g. forget=0.7, up_headroom=0)")
    p.add_argument("--sup", action="append", default=[], metavar="KEY=VALUE",
                   help="a [supervisor] parameter of every run (e.g. rejoin_tau_s=2)")
    p.add_argument("--phases", action="store_true", help="also the squared error per time span")
    p.add_argument("--bound", type=float, action="append", default=[], metavar="U_MAX",
                   help="the least RMS any controller with |u_s| <= U_MAX could reach after auto's hold")
    a = p.parse_args(argv)
    for kv in a.set:
        key, val = kv.split("=", 1)
        TUNING[key] = int(val) if key in ("confirm", "up_headroom", "down_hysteresis", "lower_every", "raise_every") else float(val)
    for kv in a.sup:
        key, val = kv.split("=", 1)
        SUPERVISOR[key] = int(val) if key in ("max_conceal", "resume_samples") else float(val)
    if a.write_traces:
        write_traces()
        return 0
    rows: dict[str, dict] = {}
    for name in a.only.split(","):
        ways = {}
        for way in ("free", "freemax", "max", "start", "auto"):
            r = run_case(name, way, a.duration, a.retime)
            delays = trace_delays(name, a.duration)
            r["h"] = fixed_h(float(delays.max())) if way in ("max", "freemax") else fixed_h(float(delays[0]))
            ways[way] = r
        rows[name] = ways
    print(table(rows, a.retime))
    if a.phases:
        print(phases(rows))
    for name, ways in rows.items():
        for u_max in a.bound if ways["auto"]["hold_left_n"] else ():
            after, total = catch_up_bound(ways["auto"], u_max)
            steps = len(ways["auto"]["error"])
            print(f"  {name}: after auto's hold (tick {ways['auto']['hold_left_n'][0]}), |u_s| <= {u_max:g} N, "
                  f"master known: sum e^2 >= {after:.4f} m^2, with the run's before {total:.4f} m^2: RMS >= "
                  f"{np.sqrt(total / steps):.4f} m (h fixed at the maximum: {ways['max']['rms_m']:.4f} m)")
    for name, ways in rows.items():
        for e in ways["auto"]["h_changes"]:
            print(f"  {name}: t = {e['t_s']:.2f} s {e['role']}: {e['detail']}")
    if a.figure is not None and "step-up" in rows:
        figure(rows["step-up"], "step-up", a.duration, a.figure)
    if a.json is not None:
        slim = {n: {w: {k: v for k, v in r.items() if k not in ("error", "h_ms", "h_sm", "x_m", "x_s", "v_s")} for w, r in ways.items()}
                for n, ways in rows.items()}
        a.json.write_text(json.dumps(slim, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
