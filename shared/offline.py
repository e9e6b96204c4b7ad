"""`teleop sim`: run a scenario offline and write metrics.json, figure.png and recording.rrd."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from .forces import ForceProfile
from .metrics import poles_summary, tracking_metrics
from .scenario import Scenario
from .sim import SimResult, simulate

# sim trace name -> Rerun entity path (docs/rerun.md)
ENTITY = {
    "x_m": "/positions/x_m", "x_s": "/positions/x_s", "x_m_pred": "/positions/x_m_pred",
    "F_h": "/forces/F_h", "F_e": "/forces/F_e", "F_e_felt": "/forces/F_e_felt",
    "error": "/tracking/error", "u_s": "/control/u_s", "w": "/control/w", "dw": "/control/dw", "e": "/control/e",
}


def scenario_info(scen: Scenario) -> dict:
    c = scen.dgpc
    return {"name": scen.name, "description": scen.description, "controller": scen.controller,
            "duration_s": scen.duration, "Ts_s": c.Ts, "h_design_s": c.h, "delay_ms_s": scen.delay_ms,
            "delay_sm_s": scen.delay_sm, "Hw": c.Hw, "Hp": c.Hp, "Hu": c.Hu, "R": c.R, "Q": c.Q,
            "scaling": c.scaling, "placement": c.placement, "force": scen.force.name,
            "plant": asdict(scen.plant), "model": asdict(scen.model)}


def metrics_of(res: SimResult) -> dict:
    scen = res.scen
    m = tracking_metrics(res.traces, scen.plant, scen.Ts, scen.samples(scen.delay_ms))
    m.update(poles_summary(res.poles))
    m["floor_ratio"] = m["rms_error_m"] / m["prediction_floor_rms_m"]
    return m


def run_to_dir(scen: Scenario, out: Path, force_csv: Path | None = None, figure: bool = True,
               recording: bool = True, recording_id: str | None = None) -> dict:
    if force_csv is not None:
        scen = replace(scen, force=ForceProfile.from_csv(force_csv))
    res = simulate(scen)
    out.mkdir(parents=True, exist_ok=True)
    metrics = metrics_of(res)
    doc = {"scenario": scenario_info(scen), **metrics}
    (out / "metrics.json").write_text(json.dumps(doc, indent=2) + "\n")
    if figure:
        from .figure import make_figure

        tr = dict(res.traces)
        d = scen.samples(scen.delay_ms)
        tr["x_m_delayed"] = np.concatenate([np.full(d, np.nan), tr["x_m"][: len(tr["x_m"]) - d]])
        make_figure(res.t, tr, out / "figure.png", title=f"{scen.name}: {scen.description}", h=scen.delay_ms)
    if recording:
        from .rerun_log import open_recording, write_traces

        rec = open_recording(recording_id or f"sim-{scen.name}", save=out / "recording.rrd")
        steps = np.arange(len(res.t))
        write_traces(rec, steps, {ENTITY[k]: res.traces[k] for k in ENTITY}, scen.Ts)
        rec.flush()
        rec.disconnect()
    return doc
