"""`teleop sim`: run a scenario offline and write metrics.json, figure.png and recording.rrd."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from ..core.force_predict import floor_metrics
from ..core.forces import ForceProfile
from ..core.metrics import bilateral_metrics, poles_summary, tracking_metrics
from ..core.scenario import Scenario
from ..core.sim import SimResult, simulate

# sim trace name -> Rerun entity path (docs/rerun.md)
ENTITY = {
    "x_m": "/positions/x_m", "x_s": "/positions/x_s", "x_m_pred": "/positions/x_m_pred",
    "F_h": "/forces/F_h", "F_e": "/forces/F_e", "F_e_felt": "/forces/F_e_felt",
    "error": "/tracking/error", "u_s": "/control/u_s", "w": "/control/w", "dw": "/control/dw", "e": "/control/e",
    "state": "/supervisor/slave_state", "op_state": "/supervisor/operator_state",
}


def scenario_info(scen: Scenario) -> dict:
    c = scen.dgpc
    return {"name": scen.name, "description": scen.description, "controller": scen.controller,
            "duration_s": scen.duration, "Ts_s": c.Ts, "h_design_s": c.h, "delay_ms_s": scen.delay_ms,
            "delay_sm_s": scen.delay_sm, "Hw": c.Hw, "Hp": c.Hp, "Hu": c.Hu, "R": c.R, "Q": c.Q,
            "scaling": c.scaling, "placement": c.placement, "force": scen.force.name,
            "operator": asdict(scen.operator), "controller_params": scen.controller_params,
            "plant": asdict(scen.plant), "model": asdict(scen.model), "limits": asdict(scen.limits),
            "supervisor": asdict(scen.supervisor), "force_predictor": asdict(scen.force_predictor)}


def force_metrics(tr: dict) -> dict:
    """The forces a fault shows first (docs/safety.md): the slave's command, its rate, the felt force."""
    u = np.asarray(tr["u_s"], float)
    return {"max_abs_u_s_N": float(np.max(np.abs(u))) if u.size else float("nan"),
            "max_abs_du_s_N": float(np.max(np.abs(np.diff(u)))) if u.size > 1 else 0.0,
            "max_abs_F_e_felt_N": float(np.max(np.abs(tr["F_e_felt"]))) if u.size else float("nan")}


def metrics_of(res: SimResult) -> dict:
    scen = res.scen
    m = tracking_metrics(res.traces, scen.plant, scen.Ts, scen.samples(scen.delay_ms))
    if np.all(np.isfinite(res.poles)):
        m.update(poles_summary(res.poles))
    floor = m["prediction_floor_rms_m"]  # 0 with h = 0: nothing to predict, no ratio (null in JSON)
    m["floor_ratio"] = m["rms_error_m"] / floor if floor > 0 else None
    m.update(floor_metrics(res.traces, scen.plant, scen.Ts, scen.samples(scen.delay_ms), scen.force_predictor))
    m.update(force_metrics(res.traces))
    m.update(bilateral_metrics(res.traces, scen.samples(scen.delay_ms), scen.samples(scen.delay_sm)))
    if res.supervisor is not None:
        m["supervisor"] = {role: {k: v for k, v in s.items() if k != "events"} for role, s in res.supervisor.items()}
        m["events"] = sorted(res.supervisor["slave"]["events"] + res.supervisor["operator"]["events"],
                             key=lambda e: e["t_s"])
    if res.links is not None:
        m["links"] = res.links
    return m


def run_to_dir(scen: Scenario, out: Path, force_csv: Path | None = None, figure: bool = True,
               recording: bool = True, recording_id: str | None = None, channel_config: Path | None = None,
               seed: int = 1) -> dict:
    """channel_config: the channel's impairment TOML ([ms], [sm]; docs/channel.md), applied offline with
    the channel's own seeded model (shared/core/link.py): the same faults as `teleop run --channel-config`."""
    if force_csv is not None:
        scen = replace(scen, force=ForceProfile.from_csv(force_csv))
    channel = None
    if channel_config is not None:
        from ..core.impairments import load_channel_config

        channel = load_channel_config(channel_config, *scen.channel_delays)
    res = simulate(scen, channel=channel, seed=seed)
    out.mkdir(parents=True, exist_ok=True)
    metrics = metrics_of(res)
    doc = {"scenario": scenario_info(scen), **metrics}
    if channel is not None:
        doc["channel"] = {"config": {k: c.to_dict() for k, c in channel.items()}, "seed": seed}
    (out / "metrics.json").write_text(json.dumps(doc, indent=2) + "\n")
    if figure:
        from ..views.figure import make_figure

        tr = dict(res.traces)
        d = scen.samples(scen.delay_ms)
        tr["x_m_delayed"] = np.concatenate([np.full(d, np.nan), tr["x_m"][: len(tr["x_m"]) - d]])
        make_figure(res.t, tr, out / "figure.png", title=f"{scen.name}: {scen.description}", h=scen.delay_ms)
    if recording:
        from ..views.rerun_log import log_events, open_recording, write_traces

        rec = open_recording(recording_id or f"sim-{scen.name}", save=out / "recording.rrd")
        steps = np.arange(len(res.t))
        write_traces(rec, steps, {ENTITY[k]: res.traces[k] for k in ENTITY}, scen.Ts)
        log_events(rec, metrics.get("events", []), scen.Ts)
        rec.flush()
        rec.disconnect()
    return doc


def replay(run_dir: Path, scenario: str | None = None, controller: str | None = None) -> dict:
    """`teleop sim --replay RUN_DIR`: the offline run of a distributed run folder (teleop run --out)
    with what the run recorded: the operator's F_h of every tick (a console run's person, a force
    profile's values), the channel's seeded impairments and its live network changes, the playout
    delays both ends used. Returns the comparison of x_s with the run's own, step by step."""
    from ..core.impairments import ImpairmentConfig
    from ..core.scenario import load, replay_scenario, with_overrides
    from .summary import live_changes

    parts = Path(run_dir) / "parts"
    try:
        summary = json.loads((Path(run_dir) / "summary.json").read_text())
        op = json.loads((parts / "operator.json").read_text())
        sl = json.loads((parts / "slave.json").read_text())
        top, tsl = np.load(parts / "operator.npz"), np.load(parts / "slave.npz")
    except (OSError, ValueError) as e:
        raise ValueError(f"--replay {run_dir}: not a finished run folder of `teleop run` ({e})") from None
    scen = with_overrides(load(scenario or summary["scenario"]), controller or op.get("controller"))
    N = min(len(top["F_h"]), len(tsl["x_s"]))
    scen = replace(replay_scenario(scen, top["F_h"][:N]), delay_ms=sl["d"] * scen.Ts, delay_sm=op["d"] * scen.Ts)
    channel, seed, changes = None, 1, {}
    ch_path = parts / "channel.json"
    if ch_path.exists():
        ch = json.loads(ch_path.read_text())
        channel = {d: ImpairmentConfig.from_dict(ch["config"][d]) for d in ("ms", "sm")}
        seed, changes = int(ch["seed"]), live_changes(ch)
    res = simulate(scen, check=False, channel=channel, seed=seed, poles=False, changes=changes)
    diff = np.abs(res.traces["x_s"][:N] - tsl["x_s"][:N])
    return {"run": str(run_dir), "steps": N, "scenario": scen.name, "controller": scen.controller,
            "operator_model": op.get("operator_model"), "live_changes": sum(len(v) for v in changes.values()),
            "max_abs_diff_x_s_m": float(diff.max()) if N else None,
            "max_abs_diff_x_m_m": float(np.max(np.abs(res.traces["x_m"][:N] - top["x_m"][:N]))) if N else None,
            "first_step_over_1e-9": int(np.argmax(diff > 1e-9)) if np.any(diff > 1e-9) else None}
