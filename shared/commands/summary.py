"""summary.json of a distributed run, assembled from each process's result files (parts/)."""

from __future__ import annotations

import contextlib
import json
import resource
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..core.force_predict import floor_metrics
from ..core.metrics import bilateral_metrics, coincident_stalls, tracking_metrics
from ..core.scenario import Scenario, replay_scenario
from ..core.sim import simulate


def _direction(rx: dict, sent_by_sender: int, d: int, steps_rx: int, channel: dict | None,
               sender_partial: bool = False) -> dict:
    """sent = the samples the sender put (its own count); consumed = the k its receiver's ticks took
    (k = 1 .. steps_rx - 1 - d: tick n takes k = n - d), each released (taken at its tick), late
    (arrived after its tick) or lost (never arrived): consumed == released + late + lost.
    rejected == sum(rejected_reasons): every refused arrival, by reason (decoder and tag reasons,
    `unexpected_type`, and the mailbox's `out_of_window`, `buffer_full`, `future_t_send`,
    `old_t_send`); duplicates and stale arrivals are counted apart (they are copies or late).
    slack_s: tick time minus arrival time (negative for the late ones, docs/timing.md)."""
    consumed = max(0, min(steps_rx - 1 - d, sent_by_sender))
    sent_from = "sender"
    if sender_partial and rx.get("takes", 0) > consumed:
        # a killed sender's count is its last checkpoint's (up to 1 s old); the receiver took a sample
        # (or found none) for every k it consumed, which is what the sender had to send for them
        consumed, sent_from = rx["takes"], "receiver (the sender's last checkpoint is older)"
    reasons = dict(rx.get("rejected_reasons") or {})
    for name, key in (("unexpected_type", "wrong_type"), ("out_of_window", "out_of_window"),
                      ("buffer_full", "rejected"), ("future_t_send", "future_t_send"),
                      ("old_t_send", "old_t_send"), ("wrong_schema", "wrong_schema")):
        if rx.get(key):
            reasons[name] = reasons.get(name, 0) + rx[key]
    out = {
        "sent": sent_by_sender,
        "consumed": consumed,
        "consumed_counted_by": sent_from,
        "released": rx["taken_ok"],
        "late": rx["late"],
        "lost": rx["lost"],
        "duplicates": rx["duplicate"],
        "rejected": sum(reasons.values()),
        "rejected_reasons": reasons,
        "delay_s": rx["delay"],
        "slack_s": rx["slack"],
        "playout_delay_s": rx["playout_delay"],
        "clock_offset_s": rx["offset"],
    }
    out["identity_ok"] = out["consumed"] == out["released"] + out["late"] + out["lost"]
    if channel is not None:
        # per-step maps stay in parts/channel.json; the summary keeps the counts
        out["channel"] = {k: v for k, v in channel.items() if k != "applied_delay_by_k"}
    return out


def _same_faults(ref: Scenario, chs: list[dict]) -> object:
    """simulate() with the impairments the channel applied (one uninterrupted instance only: a
    restarted channel draws fresh random streams), or None when there were none to apply."""
    from ..core.impairments import ImpairmentConfig

    if len(chs) != 1 or "config" not in chs[0] or "seed" not in chs[0]:
        return None
    try:
        cfg = {d: ImpairmentConfig.from_dict(chs[0]["config"][d]) for d in ("ms", "sm")}
    except (KeyError, ValueError):
        return None
    changes = live_changes(chs[0])
    plain = all(c == ImpairmentConfig(delay_s=c.delay_s) for c in cfg.values())
    if (plain and not changes) or ref.dgpc.placement != "slave":
        return None
    return simulate(ref, check=False, channel=cfg, seed=int(chs[0]["seed"]), poles=False, changes=changes)


def live_changes(ch: dict) -> dict[str, list]:
    """The console's live network changes the channel applied: {dir: [(k, ImpairmentConfig)]}."""
    from ..core.impairments import ImpairmentConfig

    out: dict[str, list] = {"ms": [], "sm": []}
    for c in ch.get("changes", []):
        out[c["dir"]].append((int(c["k"]), ImpairmentConfig.from_dict(c["config"])))
    return out if out["ms"] or out["sm"] else {}


@dataclass
class _Parts:
    """What parts/ held: each process's json (None when missing or unreadable) and traces."""

    op: dict | None
    sl: dict | None
    chs: list[dict]                  # the channel's instances
    ch: dict | None                  # ... merged
    orch: dict | None
    top: dict[str, np.ndarray] | None
    tsl: dict[str, np.ndarray] | None
    missing: list[str]               # what could not be used (the summary's "missing", this list)

    @property
    def n_op(self) -> int:
        return len(self.top["x_m"]) if self.top is not None and "x_m" in self.top else 0

    @property
    def n_sl(self) -> int:
        return len(self.tsl["x_s"]) if self.tsl is not None and "x_s" in self.tsl else 0


def _read_parts(parts: Path, channel: bool) -> _Parts:
    missing: list[str] = []
    op = _read_json(parts / "operator.json", missing)
    sl = _read_json(parts / "slave.json", missing)
    if op is None and sl is None:
        raise ValueError(f"{parts}: neither operator.json nor slave.json; nothing to summarise")
    chs = _instances(parts, "channel", missing) if channel else []
    if channel and not chs:
        missing.append("channel.json")
    ch = merge_channel(chs)
    orch = _read_json(parts / "orchestrator.json", None)
    top = _read_npz(parts / "operator.npz", missing)
    tsl = _read_npz(parts / "slave.npz", missing)
    return _Parts(op, sl, chs, ch, orch, top, tsl, missing)


def _tracking(P: _Parts, scen: Scenario, N: int, d_ms: int, d_sm: int
              ) -> tuple[dict, np.ndarray | None, float | None]:
    """The tracking metrics over the N steps both ends have, |x_s - x_s(offline)| per step, and the
    largest difference to the offline run with the channel's own faults (None when not applicable)."""
    top, tsl = P.top, P.tsl
    Ts = scen.Ts
    joint = {}
    if N:
        joint = {"x_m": top["x_m"][:N], "v_m": top["v_m"][:N], "F_h": top["F_h"][:N],
                 "F_e_felt": top["F_e_felt"][:N], "x_s": tsl["x_s"][:N], "F_e": tsl["F_e"][:N],
                 "x_m_pred": tsl["x_m_pred"][:N], "u_s": tsl["u_s"][:N]}
        if "x_int" in top:
            joint["x_int"] = top["x_int"][:N]
    tracking: dict = dict.fromkeys(("rms_error_m", "max_error_m", "rms_reference_m", "prediction_floor_rms_m",
                                    "rms_lag_m"))
    diff = None
    same_faults = None
    if N > d_ms:
        tracking = tracking_metrics(joint, scen.plant, Ts, d_ms)
        tracking.update(floor_metrics(joint, scen.plant, Ts, d_ms, scen.force_predictor))  # with a predictor
        tracking.update(bilateral_metrics(joint, d_ms, d_sm))  # the metrics every scheme is compared on
        ref = replace(scen, duration=N * Ts, delay_ms=d_ms * Ts, delay_sm=d_sm * Ts)
        # [playout] h = "auto" adapts to a channel: the constant-delay reference is the starting h's
        const = replace(ref, playout=replace(ref.playout, h=None)) if ref.playout.auto else ref
        sim = simulate(const, check=False, poles=False)  # only its x_s is compared
        diff = np.abs(joint["x_s"] - sim.traces["x_s"][:N])
        faulted = _same_faults(ref, P.chs)
        if faulted is not None:
            same_faults = float(np.max(np.abs(joint["x_s"] - faulted.traces["x_s"][:N])))
    return tracking, diff, same_faults


def _get(doc: dict | None, *keys: str) -> object:
    for k in keys:
        if not isinstance(doc, dict):
            return None
        doc = doc.get(k)
    return doc


def _direction_of(P: _Parts, rx_doc: dict | None, rx_key: str, tx_doc: dict | None, d: int, name: str
                  ) -> dict | None:
    if rx_doc is None or tx_doc is None:
        return None
    try:
        return _direction(rx_doc[rx_key], tx_doc["sent"], d, rx_doc["steps"],
                          P.ch["directions"][name] if P.ch else None, sender_partial=bool(tx_doc.get("partial")))
    except KeyError as e:
        P.missing.append(f"{name} counts ({e} not in the receiver's json)")
        return None


def assemble(out: Path, scen: Scenario, rid: str, channel: bool = True, wall_s: float | None = None,
             run_info: dict | None = None, self_cpu_label: str = "orchestrator_and_router") -> dict:
    """summary.json, figure.png and recording.rrd from parts/. Works on what a crash left: a missing
    or checkpointed (partial) json, a missing npz, traces of different lengths; what could not be
    used is listed under "missing" and the summary is then marked "partial": true. The channel's
    instances (channel.json, channel-2.json, ...) are merged: counters summed, per-instance detail kept."""
    parts = out / "parts"
    P = _read_parts(parts, channel)
    op, sl, chs, missing = P.op, P.sl, P.chs, P.missing
    n_op, n_sl = P.n_op, P.n_sl
    N = min(n_op, n_sl)  # steps both ends have
    person = op is not None and op.get("operator_model") == "console"
    if person and P.top is not None and "F_h" in P.top:  # the offline run replays the person's F_h (issue 21)
        scen = replay_scenario(scen, P.top["F_h"])
        t = np.arange(len(P.top["F_h"])) * scen.Ts  # force.csv: `teleop sim --force-csv` replays it as well
        (out / "force.csv").write_text("t,F_h\n" + "".join(f"{a!r},{b!r}\n" for a, b in zip(t.tolist(), P.top["F_h"].tolist(), strict=True)))
    d_ms = sl["d"] if sl is not None else scen.samples(scen.delay_ms)
    d_sm = op["d"] if op is not None else scen.samples(scen.delay_sm)
    tracking, diff, same_faults = _tracking(P, scen, N, d_ms, d_sm)
    partial_parts = [p for p, doc in (("operator", op), ("slave", sl)) if doc is not None and doc.get("partial")]
    partial_parts += [f"channel instance {c.get('instance', i + 1)}" for i, c in enumerate(chs) if c.get("partial")]
    # a run the person stopped (console Stop, Ctrl-C) is complete at the steps both ends made
    expected = N if person and (op.get("stopped_by_person") or op.get("steps", 0) < scen.steps) else scen.steps
    short = [f"{r}: {n} of {expected} steps" for r, n in (("operator", n_op), ("slave", n_sl)) if n < expected]
    partial = bool(missing or partial_parts or short)  # before the directions add to missing, as always
    summary = {
        "scenario": scen.name, "controller": scen.controller,
        "operator_model": "console" if person else scen.operator.model,
        "run_id": _get(sl, "run_id") or _get(op, "run_id"), "recording_id": rid,
        "steps": N, "Ts_s": scen.Ts,
        "partial": partial, "missing": missing, "partial_parts": partial_parts, "short": short,
        "h_ms_s": d_ms * scen.Ts, "h_sm_s": d_sm * scen.Ts,
        "ms": _direction_of(P, sl, "master_in", op, d_ms, "ms"),
        "sm": _direction_of(P, op, "feedback", sl, d_sm, "sm"),
        **tracking,
        "max_abs_diff_vs_sim_m": float(diff.max()) if diff is not None else None,
        # the offline run with the channel's own seeded impairments (teleop sim --channel-config --seed)
        "max_abs_diff_vs_sim_same_faults_m": same_faults,
        "first_step_diff_over_1e-6": (int(np.argmax(diff > 1e-6)) if diff is not None and np.any(diff > 1e-6)
                                      else None),
        **_process_reports(P, self_cpu_label, scen.Ts),
        "wall_s": wall_s,
        **_sealing(op, sl),  # a summary of processes started by hand: what they said
        **(run_info or {}),  # teleop run: session_name, router_endpoint, sealed, key_id (attachable)
    }
    if P.ch is not None and len(chs) > 1:
        summary["channel_instances"] = P.ch["instances"]
    _write_summary(out, summary)
    _figure(out, scen, P, d_ms, partial=summary["partial"])
    summary["recording_source"], lost = _recording(out, parts, rid, P.top, P.tsl, scen.Ts)
    missing.extend(lost)
    summary["partial"] = bool(missing or partial_parts or short)
    _write_summary(out, summary)
    return summary


def _process_reports(P: _Parts, self_cpu_label: str, Ts: float) -> dict:
    """The summary's keys that gather what each process reported: command peaks, supervisor, events,
    concealment, loop timing, clocks, CPU, checkpoints, real-time."""
    op, sl, chs, orch = P.op, P.sl, P.chs, P.orch
    u_s = P.tsl["u_s"] if P.tsl is not None and "u_s" in P.tsl else None
    felt = P.top["F_e_felt"] if P.top is not None and "F_e_felt" in P.top else None
    return {
        "max_abs_u_s_N": _max_abs(u_s),
        "max_abs_du_s_N": _max_abs(np.diff(u_s)) if u_s is not None else None,
        "max_abs_F_e_felt_N": _max_abs(felt),
        "supervisor": {"slave": _get(sl, "supervisor"), "operator": _get(op, "supervisor")},
        "events": merge_events([op, sl, *chs, orch]),
        "concealed": {"master_at_slave": _get(sl, "concealed"), "slave_at_operator": _get(op, "concealed")},
        "loops": {"operator": _get(op, "timing"), "slave": _get(sl, "timing")},
        "machine_stalls": _machine_stalls(P, Ts),
        "clock": {"slave_to_operator": _get(sl, "clock"), "operator_to_slave": _get(op, "clock")},
        "cpu_s": {"operator": _get(op, "cpu_s"), "slave": _get(sl, "cpu_s"),
                  "channel": P.ch["cpu_s"] if P.ch else None,
                  self_cpu_label: _self_cpu()},  # `teleop run`'s own process, or `teleop summarize`'s
        "checkpoints": {r: _get(doc, "checkpoints") for r, doc in (("operator", op), ("slave", sl))},
        # the cyclic collector's pauses in each process during the run (rt.GcPauses; None: not recorded)
        "gc": {"operator": _get(op, "gc"), "slave": _get(sl, "gc"), "channel": _get(chs[0], "gc") if chs else None},
        # what --realtime got in each process ({"requested": False} without it; None: not recorded)
        "realtime": {"operator": _get(op, "realtime"), "slave": _get(sl, "realtime"),
                     "channel": _get(chs[0], "realtime") if chs else None, "router": _get(orch, "realtime")},
    }


def _machine_stalls(P: _Parts, Ts: float) -> dict | None:
    """metrics.coincident_stalls of the two loops' per-tick period errors; None without both traces."""
    if P.top is None or P.tsl is None or "period_error_ms" not in P.top or "period_error_ms" not in P.tsl:
        return None
    return coincident_stalls(P.top["period_error_ms"], P.tsl["period_error_ms"], Ts)


def _figure(out: Path, scen: Scenario, P: _Parts, d_ms: int, partial: bool) -> None:
    """figure.png over every step either end has (the shorter trace padded with NaN); a failure is
    listed under "missing", the summary is written anyway."""
    Ts = scen.Ts
    n_fig = max(P.n_op, P.n_sl)
    fig: dict[str, np.ndarray] = {}
    for src, keys in ((P.top, ("x_m", "F_h", "F_e_felt")), (P.tsl, ("x_s", "F_e", "x_m_pred", "u_s"))):
        for k in keys:
            if src is not None and k in src:
                fig[k] = _pad(src[k], n_fig)
    if "x_m" in fig:
        fig["x_m_delayed"] = np.concatenate([np.full(d_ms, np.nan), fig["x_m"]])[:n_fig]
    if "x_m" in fig and "x_s" in fig:
        fig["error"] = fig["x_s"] - fig["x_m"]
    try:
        from ..views.figure import make_figure

        make_figure(np.arange(n_fig) * Ts, fig, out / "figure.png",
                    title=f"{scen.name}: distributed run over Zenoh" + (" (partial)" if partial else ""),
                    h=d_ms * Ts)
    except Exception as e:  # noqa: BLE001 - the summary must still be written
        P.missing.append(f"figure.png ({e})")


def _sealing(op: dict | None, sl: dict | None) -> dict:
    """sealed / key_id as the operator and the slave wrote them; sealed only when both were (one
    end unsealed means the run was not). Empty when neither says (older results)."""
    said = [d for d in (op, sl) if isinstance(d, dict) and "sealed" in d]
    if not said:
        return {}
    ids = {d.get("key_id") for d in said}
    return {"sealed": all(bool(d["sealed"]) for d in said), "key_id": ids.pop() if len(ids) == 1 else None}


def _write_summary(out: Path, summary: dict) -> None:
    tmp = out / ".summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(out / "summary.json")


def _read_json(path: Path, missing: list[str] | None) -> dict | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        if missing is not None:
            missing.append(path.name)
    except (OSError, ValueError) as e:
        if missing is not None:
            missing.append(f"{path.name} (unreadable: {e})")
    return None


def _read_npz(path: Path, missing: list[str]) -> dict[str, np.ndarray] | None:
    import zipfile

    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        missing.append(path.name)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        missing.append(f"{path.name} (unreadable: {e})")
    return None


def _instances(parts: Path, role: str, missing: list[str]) -> list[dict]:
    """ROLE.json, ROLE-2.json, ... (a restarted process), in instance order."""
    found = []
    for p in parts.glob(f"{role}*.json"):
        rest = p.stem[len(role):]
        if rest == "":
            found.append((1, p))
        elif rest.startswith("-") and rest[1:].isdigit():
            found.append((int(rest[1:]), p))
    docs = []
    for i, p in sorted(found):
        doc = _read_json(p, missing)
        if doc is not None:
            doc.setdefault("instance", i)
            docs.append(doc)
    return docs


def _is_stats(d: dict) -> bool:
    return {"n", "min", "max", "mean"} <= d.keys()


def _merge(values: list) -> object:
    """One field of several instances: counters summed, lists joined, per-key counts summed, per-step
    maps united, statistics combined (n, mean, min, max exact; median and p99 the largest instance's),
    anything else the last instance's (e.g. its clock estimate)."""
    if len(values) == 1:
        return values[0]
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return sum(values)
    if all(isinstance(v, list) for v in values):
        return [x for v in values for x in v]
    if all(isinstance(v, dict) for v in values):
        if all(_is_stats(v) for v in values):
            ok = [v for v in values if v.get("n")]
            if not ok:
                return values[-1]
            n = sum(v["n"] for v in ok)
            out = dict(max(ok, key=lambda v: v["n"]))
            out.update(n=n, mean=sum(v["mean"] * v["n"] for v in ok) / n, min=min(v["min"] for v in ok),
                       max=max(v["max"] for v in ok))
            for q in ("median", "p99"):
                if all(v.get(q) is not None for v in ok):
                    out[q] = max(v[q] for v in ok)
            return out
        flat = [x for v in values for x in v.values()]
        if all(isinstance(x, int) and not isinstance(x, bool) for x in flat):
            keys = list(dict.fromkeys(k for v in values for k in v))
            return {k: sum(v.get(k, 0) for v in values) for k in keys}
        if all(k.isdigit() for v in values for k in v):  # per-step maps
            return {k: x for v in values for k, x in v.items()}
    return values[-1]


def merge_channel(docs: list[dict]) -> dict | None:
    """The channel's result over its instances (a restarted channel writes channel-2.json, ...)."""
    if not docs:
        return None
    if len(docs) == 1:
        return docs[0]
    dirs = {}
    for name in ("ms", "sm"):
        per = [d["directions"][name] for d in docs if name in d.get("directions", {})]
        keys = list(dict.fromkeys(k for p in per for k in p))
        dirs[name] = {k: _merge([p[k] for p in per if k in p]) for k in keys}
    instances = []
    for d in docs:
        inst = {k: d.get(k) for k in ("instance", "partial", "steps", "joined_late_s", "cpu_s")}
        inst["directions"] = {name: {k: v for k, v in s.items()
                                     if not isinstance(v, (list, dict)) or (isinstance(v, dict) and _is_stats(v))}
                              for name, s in d.get("directions", {}).items()}
        instances.append(inst)
    return {**docs[0], "directions": dirs, "cpu_s": sum(d.get("cpu_s") or 0.0 for d in docs),
            "partial": any(d.get("partial") for d in docs), "instances": instances}


def merge_events(docs: list[dict | None]) -> list[dict]:
    """Every process's "events", sorted by t_s (those without a time last)."""
    events = []
    for doc in docs:
        for e in (doc or {}).get("events") or []:
            if isinstance(e, dict):
                events.append({"t_s": e.get("t_s"), "n": e.get("n"), "role": e.get("role", doc.get("role")),
                               "kind": e.get("kind"), "detail": e.get("detail", "")})
    return sorted(events, key=lambda e: (e["t_s"] is None, e["t_s"] or 0.0))


def _max_abs(x: np.ndarray | None) -> float | None:
    if x is None:
        return None
    x = np.abs(np.asarray(x, dtype=float))
    x = x[np.isfinite(x)]
    return float(x.max()) if x.size else None


def _pad(x: np.ndarray, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=float)[:n]
    return np.concatenate([x, np.full(n - len(x), np.nan)])


def _self_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _recording(out: Path, parts: Path, rid: str, top: dict | None, tsl: dict | None,
               Ts: float) -> tuple[str, list[str]]:
    """recording.rrd: the monitor's (parts/monitor.rrd, moved), or, when the monitor did not run or
    wrote nothing readable, one rebuilt here from the processes' traces (positions, forces, control,
    tracking error where both ends are there; no scene, no telemetry-only traces). Returns (source, missing)."""
    mon = parts / "monitor.rrd"
    if mon.exists() and mon.stat().st_size > 0:
        from ..views.rerun_log import has_entities

        with contextlib.suppress(Exception):  # unreadable: rebuilt below
            if has_entities(mon, ("/positions/x_s", "/positions/x_m")):
                mon.replace(out / "recording.rrd")
                return "monitor", []
    names = {"x_m": "/positions/x_m", "F_h": "/forces/F_h", "F_e_felt": "/forces/F_e_felt",
             "x_s": "/positions/x_s", "x_m_pred": "/positions/x_m_pred", "x_m_rx": "/positions/x_m_delayed",
             "F_e": "/forces/F_e", "u_s": "/control/u_s", "w": "/control/w", "dw": "/control/dw", "e": "/control/e",
             "period_error_ms": "/timing/slave/period_error_ms"}
    sides = [t for t in (top, tsl) if t is not None]
    if not sides:
        return "none", ["recording.rrd (no monitor recording and no traces)"]
    from ..views.rerun_log import open_recording, write_traces

    rec = open_recording(rid, save=out / "recording.rrd", role="post")
    for t in sides:
        tr = {path: np.asarray(t[k], dtype=float) for k, path in names.items() if k in t}
        if tr:
            write_traces(rec, np.arange(len(next(iter(tr.values())))), tr, Ts)
    if top is not None and tsl is not None and "x_m" in top and "x_s" in tsl:
        n = min(len(top["x_m"]), len(tsl["x_s"]))
        trk = {"/tracking/error": tsl["x_s"][:n] - top["x_m"][:n]}
        if "x_m_pred" in tsl:
            trk["/tracking/prediction_error"] = top["x_m"][:n] - tsl["x_m_pred"][:n]
        write_traces(rec, np.arange(n), trk, Ts)
    rec.flush()
    rec.disconnect()
    return "traces", []


def print_table(s: dict) -> None:
    def st(d: dict | None, scale: float = 1e3) -> str:
        if not d or d.get("median") is None:
            return "-"
        return f"{d['min'] * scale:.2f} / {d['median'] * scale:.2f} / {d['p99'] * scale:.2f} / {d['max'] * scale:.2f}"

    def mm(v: float | None) -> str:
        return "-" if v is None else f"{v * 1e3:.1f} mm"

    def num(v: float | None, unit: str = "") -> str:
        return "-" if v is None else f"{v:.3g}{unit}"

    ms, sm = s["ms"] or {}, s["sm"] or {}
    rows = [("", "master -> slave", "slave -> master")]
    for key in ("sent", "consumed", "released", "late", "lost", "duplicates", "rejected"):
        rows.append((key, str(ms.get(key, "-")), str(sm.get(key, "-"))))
    rows.append(("delay ms (min/med/p99/max)", st(ms.get("delay_s")), st(sm.get("delay_s"))))
    rows.append(("slack ms (min/med/p99/max)", st(ms.get("slack_s")), st(sm.get("slack_s"))))
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print()
    for r in rows:
        print(f"  {r[0]:<{w0}}  {r[1]:<{w1}}  {r[2]}")
    print(f"\n  tracking: rms error {mm(s['rms_error_m'])}, max {mm(s['max_error_m'])}, "
          f"prediction floor {mm(s['prediction_floor_rms_m'])}, rms lag {mm(s['rms_lag_m'])}")
    print(f"  max |x_s - x_s(teleop sim)| = {num(s['max_abs_diff_vs_sim_m'], ' m')}")
    if "sealed" in s:
        print(f"  session {s.get('session_name')} on {s.get('router_endpoint')}: "
              + ("sealed" if s["sealed"] else "UNSEALED (--insecure)"))
    print(f"  max |u_s| {num(s.get('max_abs_u_s_N'), ' N')}, max |du_s| {num(s.get('max_abs_du_s_N'), ' N')}, "
          f"max |F_e felt| {num(s.get('max_abs_F_e_felt_N'), ' N')}")
    lo, ls = s["loops"]["operator"], s["loops"]["slave"]
    if lo and ls:
        print(f"  loops: operator period error p99 {lo['period_error_ms']['p99']:.2f} ms, "
              f"missed {lo['missed_deadlines']}; slave p99 {ls['period_error_ms']['p99']:.2f} ms, "
              f"missed {ls['missed_deadlines']}")
    ms_ = s.get("machine_stalls")
    if ms_ and ms_["n"]:
        print(f"  machine stalls (both loops >= {ms_['threshold_ms']:g} ms late at once): {ms_['n']}, at "
              + ", ".join(f"{e['t_s']:.2f} s ({e['ms']:.1f} ms)" for e in ms_["events"][:6])
              + (" ..." if ms_["n"] > 6 else ""))
    cpu = s["cpu_s"]
    print("  cpu s: " + ", ".join(f"{k} {v:.2f}" for k, v in cpu.items() if v is not None))
    gcs = {k: v for k, v in (s.get("gc") or {}).items() if v}
    if gcs:
        print("  gc pauses: " + ", ".join(f"{k} max {max(v['max_ms']):.2f} ms, {len(v['long'])} of "
                                          f">= {v['long_ms']:g} ms" for k, v in gcs.items()))
    events = s.get("events") or []
    if events:
        kinds: dict[str, int] = {}
        for e in events:
            kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
        print(f"  events: {len(events)} (" + ", ".join(f"{k} {n}" for k, n in kinds.items()) + ")")
    if s.get("partial"):
        why = s.get("missing", []) + s.get("partial_parts", []) + s.get("short", [])
        print("  PARTIAL: " + "; ".join(why))
