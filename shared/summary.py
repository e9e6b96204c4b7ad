"""summary.json of a distributed run, assembled from each process's result files (parts/)."""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from .metrics import tracking_metrics
from .scenario import Scenario
from .sim import simulate


def _direction(rx: dict, sent_by_sender: int, d: int, steps_rx: int, channel: dict | None) -> dict:
    """Counts over the steps the receiver consumed: k = 1 .. steps_rx - 1 - d (tick n takes k = n - d)."""
    consumed = max(0, min(steps_rx - 1 - d, sent_by_sender))
    out = {
        "sent": consumed,
        "released": rx["taken_ok"] + rx["early"],
        "released_at_tick": rx["early"],  # arrived in time, but its sender created it late (docs/timing.md)
        "late": rx["late"],
        "lost": rx["lost"],
        "duplicates": rx["duplicate"],
        "rejected": rx["rejected_decode"] + rx["wrong_type"] + rx["rejected"],
        "rejected_reasons": rx["rejected_reasons"],
        "delay_s": rx["delay"],
        "release_error_s": rx["release_error"],
        "playout_delay_s": rx["playout_delay"],
        "clock_offset_s": rx["offset"],
    }
    out["identity_ok"] = out["sent"] == out["released"] + out["late"] + out["lost"]
    if channel is not None:
        # per-step maps stay in parts/channel.json; the summary keeps the counts
        out["channel"] = {k: v for k, v in channel.items() if k != "applied_delay_by_k"}
    return out


def assemble(out: Path, scen: Scenario, rid: str, channel: bool = True, wall_s: float | None = None) -> dict:
    parts = out / "parts"
    op = json.loads((parts / "operator.json").read_text())
    sl = json.loads((parts / "slave.json").read_text())
    ch = json.loads((parts / "channel.json").read_text()) if channel and (parts / "channel.json").exists() else None
    top = np.load(parts / "operator.npz")
    tsl = np.load(parts / "slave.npz")
    N = min(op["steps"], sl["steps"])
    traces = {"x_m": top["x_m"][:N], "v_m": top["v_m"][:N], "F_h": top["F_h"][:N],
              "F_e_felt": top["F_e_felt"][:N], "x_s": tsl["x_s"][:N], "F_e": tsl["F_e"][:N],
              "x_m_pred": tsl["x_m_pred"][:N], "u_s": tsl["u_s"][:N]}
    d_ms, d_sm = sl["d"], op["d"]
    ref = replace(scen, duration=N * scen.Ts, delay_ms=d_ms * scen.Ts, delay_sm=d_sm * scen.Ts)
    sim = simulate(ref, check=False)
    diff = np.abs(traces["x_s"] - sim.traces["x_s"][:N])
    summary = {
        "scenario": scen.name, "recording_id": rid, "steps": N, "Ts_s": scen.Ts,
        "h_ms_s": d_ms * scen.Ts, "h_sm_s": d_sm * scen.Ts,
        "ms": _direction(sl["master_in"], op["sent"], d_ms, sl["steps"], ch["directions"]["ms"] if ch else None),
        "sm": _direction(op["feedback"], sl["sent"], d_sm, op["steps"], ch["directions"]["sm"] if ch else None),
        **tracking_metrics(traces, scen.plant, scen.Ts, d_ms),
        "max_abs_diff_vs_sim_m": float(diff.max()) if N else float("nan"),
        "first_step_diff_over_1e-6": int(np.argmax(diff > 1e-6)) if np.any(diff > 1e-6) else None,
        "concealed": {"master_at_slave": sl["concealed"], "slave_at_operator": op["concealed"]},
        "loops": {"operator": op["timing"], "slave": sl["timing"]},
        "clock": {"slave_to_operator": sl["clock"], "operator_to_slave": op["clock"]},
        "cpu_s": {"operator": op["cpu_s"], "slave": sl["cpu_s"], "channel": ch["cpu_s"] if ch else None,
                  "orchestrator_and_router": _self_cpu()},
        "wall_s": wall_s,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    from .figure import make_figure

    t = np.arange(N) * scen.Ts
    tr = dict(traces, error=traces["x_s"] - traces["x_m"])
    tr["x_m_delayed"] = np.concatenate([np.full(d_ms, np.nan), traces["x_m"][: max(0, N - d_ms)]])
    make_figure(t, tr, out / "figure.png", title=f"{scen.name}: distributed run over Zenoh", h=d_ms * scen.Ts)
    _recording(out, parts, rid, tr, scen.Ts)
    return summary


def _self_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _recording(out: Path, parts: Path, rid: str, tr: dict, Ts: float) -> None:
    """Post-run traces (tracking error needs both ends) into the same recording, then merge."""
    from .rerun_log import open_recording, write_traces

    rec = open_recording(rid, save=parts / "post.rrd", send_blueprint=False, role="post")
    steps = np.arange(len(tr["x_m"]))
    write_traces(rec, steps, {"/tracking/error": tr["error"],
                              "/tracking/prediction_error": tr["x_m"] - tr["x_m_pred"]}, Ts)
    rec.flush()
    rec.disconnect()
    files = sorted(str(p) for p in parts.glob("*.rrd"))
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    subprocess.run([rerun, "rrd", "merge", *files, "-o", str(out / "recording.rrd")], check=True,
                   capture_output=True)


def print_table(s: dict) -> None:
    def st(d: dict | None, scale: float = 1e3) -> str:
        if not d or d.get("median") is None:
            return "-"
        return f"{d['min'] * scale:.2f} / {d['median'] * scale:.2f} / {d['p99'] * scale:.2f} / {d['max'] * scale:.2f}"

    rows = [("", "master -> slave", "slave -> master")]
    for key in ("sent", "released", "late", "lost", "duplicates", "rejected"):
        rows.append((key, str(s["ms"][key]), str(s["sm"][key])))
    rows.append(("delay ms (min/med/p99/max)", st(s["ms"]["delay_s"]), st(s["sm"]["delay_s"])))
    rows.append(("release error ms", st(s["ms"]["release_error_s"]), st(s["sm"]["release_error_s"])))
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print()
    for r in rows:
        print(f"  {r[0]:<{w0}}  {r[1]:<{w1}}  {r[2]}")
    lo, ls = s["loops"]["operator"], s["loops"]["slave"]
    print(f"\n  tracking: rms error {s['rms_error_m'] * 1e3:.1f} mm, max {s['max_error_m'] * 1e3:.1f} mm, "
          f"prediction floor {s['prediction_floor_rms_m'] * 1e3:.1f} mm, rms lag {s['rms_lag_m'] * 1e3:.1f} mm")
    print(f"  max |x_s - x_s(teleop sim)| = {s['max_abs_diff_vs_sim_m']:.3g} m")
    print(f"  loops: operator period error p99 {lo['period_error_ms']['p99']:.2f} ms, "
          f"missed {lo['missed_deadlines']}; slave p99 {ls['period_error_ms']['p99']:.2f} ms, "
          f"missed {ls['missed_deadlines']}")
    cpu = s["cpu_s"]
    print("  cpu s: " + ", ".join(f"{k} {v:.2f}" for k, v in cpu.items() if v is not None))
