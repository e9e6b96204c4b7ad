"""The monitor (issue 10): the control processes import no rerun, telemetry round-trips and bad
telemetry is refused, live tracking error by step index, the scene's geometry, and real runs: the
recording the monitor writes, an unreachable --connect, a monitor that dies."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from teleop.shared.runtime.telemetry import FIELDS, TelemetryBuffer, TelemetryError, unpack
from teleop.shared.views.monitor_core import (
    RAIL_Y,
    SCENE_Y,
    SceneScale,
    TrackingMatcher,
    Workspace,
    scene_items,
    spring,
)

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "teleop.shared.cli"]


@pytest.mark.parametrize("module", ["teleop.operator.station", "teleop.slave.robot", "teleop.channel.emulator",
                                    "teleop.shared.runtime.node", "teleop.shared.cli", "teleop.shared.commands.orchestrate",
                                    "teleop.shared.views.monitor"])
def test_control_processes_do_not_import_rerun(module: str) -> None:
    # the monitor module itself imports rerun only inside run(); cli imports every subcommand's module
    code = f"import sys, {module}; print('rerun' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert r.stdout.strip() == "False", r.stdout + r.stderr


def test_no_import_rerun_in_the_process_folders() -> None:
    r = subprocess.run(["grep", "-rn", "import rerun", "operator/", "channel/", "slave/"], cwd=ROOT,
                       capture_output=True, text=True, check=False)
    assert r.returncode == 1 and r.stdout == "", r.stdout


# ------------------------------------------------------------------------------------- telemetry


def test_telemetry_round_trip_with_missing_keys_nan_and_numpy() -> None:
    buf = TelemetryBuffer("slave", 0.05, every=3)
    assert buf.add(10, {"x_s": 0.1, "e": np.float64(1e-15)}) is None
    assert buf.add(11, {"x_s": math.nan, "ms_depth": np.int64(20)}) is None
    buf.event({"n": 11, "kind": "hold_entered", "detail": "x", "obj": object()})  # non-scalars dropped
    msg = buf.add(12, {"x_s": 0.3})
    t = unpack(msg)
    assert (t.role, t.Ts, t.k, t.seq, t.done) == ("slave", 0.05, [10, 11, 12], 1, False)
    assert t.cols == {"x_s": [0.1, None, 0.3], "e": [1e-15, None, None], "ms_depth": [None, 20.0, None]}
    assert t.events == [{"n": 11, "kind": "hold_entered", "detail": "x"}]
    last = unpack(buf.take(done=True, final={"steps": 13}))
    assert last.done and last.final == {"steps": 13} and last.k == [] and last.seq == 2


def test_every_field_maps_to_a_known_entity() -> None:
    from teleop.shared.views.rerun_log import ENTITIES

    for role, fields in FIELDS.items():
        assert set(fields.values()) <= set(ENTITIES), role


@pytest.mark.parametrize("payload,reason", [
    (b"\xc1", "not_msgpack"),
    (msgpack.packb([1, 2]), "not_map"),
    (msgpack.packb({"v": 2, "type": "telemetry", "role": "slave"}), "bad_version"),
    (msgpack.packb({"v": True, "type": "telemetry", "role": "slave"}), "bad_version"),
    (msgpack.packb({"v": 1, "type": "telemetry", "role": "robot"}), "unknown_type"),
    (msgpack.packb({"v": 1, "type": "telemetry", "role": "slave", "Ts": 0.05, "k": [1, "2"], "f": {}}),
     "wrong_type"),
    (msgpack.packb({"v": 1, "type": "telemetry", "role": "slave", "Ts": 0.05, "k": [1], "f": {"x_s": [1, 2]}}),
     "wrong_type"),
    (msgpack.packb({"v": 1, "type": "telemetry", "role": "slave", "Ts": 0.05, "k": [1], "f": {"x_s": ["a"]}}),
     "wrong_type"),
    (msgpack.packb({"v": 1, "type": "telemetry", "role": "slave", "Ts": -1, "k": [1], "f": {}}), "wrong_type"),
    (b"\x00" * (2 << 20), "too_large"),
])
def test_bad_telemetry_is_refused_with_a_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(TelemetryError) as e:
        unpack(payload)
    assert e.value.reason == reason


# ------------------------------------------------------------------------------------- matching


def test_tracking_matcher_pairs_by_step_in_any_order() -> None:
    rng = np.random.default_rng(3)
    n = 500
    x_m, x_s, x_hat = rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal(n)
    x_hat[:20] = np.nan  # no prediction before the first packet
    events = [("m", k) for k in range(n)] + [("s", k) for k in range(n)] + [("p", k) for k in range(n)]
    events += [("s", 7), ("m", 7), ("p", 30)]  # duplicates count once
    order = rng.permutation(len(events))
    m = TrackingMatcher()
    err: dict[int, float] = {}
    pred: dict[int, float] = {}
    for i in order:
        src, k = events[i]
        out = m.master(k, x_m[k]) if src == "m" else m.slave(k, x_s[k]) if src == "s" else m.prediction(k, x_hat[k])
        for name, kk, v in out:
            d = err if name == "error" else pred
            assert kk not in d
            d[kk] = v
    assert sorted(err) == list(range(n)) and sorted(pred) == list(range(20, n))
    np.testing.assert_array_equal([err[k] for k in range(n)], x_s - x_m)
    np.testing.assert_array_equal([pred[k] for k in range(20, n)], (x_m - x_hat)[20:])
    assert m.rms == pytest.approx(np.sqrt(np.mean((x_s - x_m) ** 2)), rel=1e-12)
    assert m.max_abs == pytest.approx(np.max(np.abs(x_s - x_m)))
    assert m.rms_pred == pytest.approx(np.sqrt(np.mean((x_m - x_hat)[20:] ** 2)), rel=1e-12)


def test_scene_geometry_in_metres() -> None:
    sc = SceneScale.for_forces(2.0)
    assert sc.m_per_N == pytest.approx(0.075)
    items = scene_items({"x_m": 0.2, "F_h": 2.0, "F_e_felt": -0.1},
                        {"x_s": 0.15, "F_e": 0.5, "x_m_rx": 0.05, "x_m_pred": math.nan}, sc)
    assert items["master"]["center"] == (0.2, RAIL_Y["master"])
    assert items["slave"]["center"] == (0.15, RAIL_Y["slave"])
    assert items["master_received"]["center"] == (0.05, RAIL_Y["slave"])
    assert "master_predicted" not in items  # NaN: nothing to draw
    (o, v, lab), _ = items["master_forces"]["arrows"]
    assert o[0] == 0.2 and v == (0.15, 0.0) and lab.startswith("F_h")  # 2 N x 0.075 m/N
    assert items["slave_forces"]["arrows"][0][1] == (pytest.approx(0.0375), 0.0)
    pts = spring(0.15, -0.12)
    assert tuple(pts[0]) == (0.0, -0.12) and tuple(pts[-1]) == (0.15, -0.12)  # anchor at the origin to the tool
    # Rerun's 2D view has y pointing down: the master's rail is the top one, as the panel's title says
    assert RAIL_Y["master"] < 0 < RAIL_Y["slave"]


def test_the_workspace_holds_the_motion_the_anchor_and_a_label_margin() -> None:
    ws = Workspace.around(-0.69, 1.0)  # paper-1's reach in teleop sim
    assert ws.x == (pytest.approx(-0.94), pytest.approx(1.25)) and ws.y == SCENE_Y
    assert ws.holds(1.0) and ws.holds(-0.69) and not ws.holds(1.2)
    assert Workspace.around(0.2, 0.6).x == (pytest.approx(-0.25), pytest.approx(0.85))  # x = 0 stays in view
    g = ws.grown(2.0)  # a live motion beyond the scenario's: wider, and 2.0 m is inside with its margin
    assert g.holds(2.0) and g.x[0] == pytest.approx(ws.x[0]) and g.x[1] > 2.25
    assert ws.rail == (pytest.approx(-0.815), pytest.approx(1.125))


# ------------------------------------------------------------------------------------- real runs


def _run(tmp: Path, *extra: str, duration: float = 5.0, timeout: float = 240) -> tuple[dict, Path, str, float]:
    out = tmp / "out"
    t0 = time.time()
    r = subprocess.run(CLI + ["run", "--scenario", "fast", "--duration", str(duration), "--out", str(out), "--quiet",
                              "--name", f"m{os.getpid()}{len(extra)}", *extra],
                       capture_output=True, text=True, timeout=timeout, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads((out / "summary.json").read_text()), out, r.stderr, time.time() - t0


def _entities(path: Path) -> dict[str, int]:
    from rerun.chunk import RrdReader

    rd = RrdReader(path)
    n: dict[str, int] = {}
    for st in rd.recordings():
        for c in rd.stream(store=st).collect().stream():
            n[c.entity_path] = n.get(c.entity_path, 0) + c.num_rows
    return n


def _texts(path: Path, entity: str) -> list[str]:
    """The TextDocument texts logged at ``entity``, in step order."""
    from rerun.chunk import RrdReader

    rd = RrdReader(path)
    got: list[tuple[int, str]] = []
    for st in rd.recordings():
        for c in rd.stream(store=st).collect().stream():
            if c.entity_path == entity and not c.is_static:
                b = c.to_record_batch()
                for k, t in zip(b.column("step").to_pylist(), b.column("TextDocument:text").to_pylist(), strict=True):
                    got.append((k, t[0] if isinstance(t, list) else t))
    return [t for _, t in sorted(got, key=lambda kt: kt[0])]


def test_the_monitor_recording_holds_traces_tracking_scene_events(tmp_path: Path) -> None:
    from teleop.shared.views.rerun_log import read_scalars

    ch = '[ms]\ndelay_s = 0.25\nloss = {kind = "bernoulli", p = 0.1}\noutages = [[2.0, 3.0]]\n[sm]\ndelay_s = 0.25\n'
    cfg = tmp_path / "ch.toml"
    cfg.write_text(ch)
    s, out, _, _ = _run(tmp_path, "--channel-config", str(cfg), "--allow-hold", duration=6.0)
    assert s["recording_source"] == "monitor"
    rr = read_scalars(out / "recording.rrd")
    parts = out / "parts"
    sl, op = np.load(parts / "slave.npz"), np.load(parts / "operator.npz")
    # the telemetry of all three processes, exactly what they computed
    np.testing.assert_array_equal(rr["/positions/x_s"], sl["x_s"])
    np.testing.assert_array_equal(rr["/positions/x_m"], op["x_m"])
    np.testing.assert_array_equal(rr["/control/u_s"], sl["u_s"])
    # the channel reports every 0.25 s
    assert len(rr["/timing/channel/period_error_ms"]) > 15 and len(rr["/network/ms/channel_dropped"]) > 15
    assert rr["/network/ms/channel_dropped"][-1] > 0
    # the live tracking error: x_s(k) - x_m(k) from the samples, equal to the traces' at index k
    k = rr.steps["/tracking/error"]
    assert len(k) >= len(sl["x_s"]) - 2
    inside = k < len(sl["x_s"])
    np.testing.assert_allclose(rr["/tracking/error"][inside], (sl["x_s"] - op["x_m"])[k[inside]], rtol=0, atol=1e-12)
    kp = rr.steps["/tracking/prediction_error"]
    kp = kp[kp < len(sl["x_s"])]
    np.testing.assert_allclose(rr["/tracking/prediction_error"][: len(kp)], (op["x_m"] - sl["x_m_pred"])[kp],
                               rtol=0, atol=1e-12)
    e = rr["/tracking/error"][inside]
    np.testing.assert_allclose(rr["/tracking/rms_error"][inside][-1], np.sqrt(np.mean(e ** 2)), rtol=1e-9)
    np.testing.assert_allclose(rr["/positions/x_m_delayed"], sl["x_m_rx"][np.isfinite(sl["x_m_rx"])])
    ents = _entities(out / "recording.rrd")
    for ent in ("/scene/master", "/scene/slave", "/scene/environment", "/scene/master_received",
                "/scene/master_predicted", "/scene/master_forces", "/scene/slave_forces"):
        assert ents.get(ent, 0) >= 6.0 / 0.1 - 5, (ent, ents.get(ent))  # 10 Hz of step time
    assert ents["/scene/rails"] >= 1 and ents["/scenario"] == 1 and ents["/metrics"] >= 2
    # the scene is framed on the whole workspace: every position of both devices and the anchor at 0 lie
    # inside the blueprint's fixed bounds, with the label margin, and the frame is not much wider
    from teleop.shared.views.rerun_log import read_scene_bounds

    (x0, x1), (y0, y1) = read_scene_bounds(out / "recording.rrd")[-1]
    xs = np.concatenate([op["x_m"], sl["x_s"], [0.0]])
    assert x0 <= xs.min() - 0.2 and xs.max() + 0.2 <= x1 and x1 - x0 <= np.ptp(xs) + 0.6, (x0, x1, xs.min(), xs.max())
    assert (y0, y1) == SCENE_Y and y0 < RAIL_Y["master"] - 0.05 and RAIL_Y["slave"] + 0.05 < y1
    # the metrics panel follows the run: before the final one, texts that count steps already
    texts = _texts(out / "recording.rrd", "/metrics")
    so_far = [t for t in texts if t.startswith("## Metrics so far")]
    assert sum(t.startswith("## Final metrics") for t in texts) == 1 and len(so_far) >= 4, texts
    assert sum(bool(re.search(r"over [1-9]\d* steps", t)) for t in so_far) >= 3, so_far
    # the supervisor's events (loss makes it conceal and hold) reached the text log
    kinds = {e["kind"] for e in s["events"] if e["role"] == "slave"}
    assert kinds and ents.get("/events/slave", 0) >= 1, (kinds, ents)


def test_an_unreachable_connect_is_reported_within_5_s_and_the_run_goes_on(tmp_path: Path) -> None:
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        port = so.getsockname()[1]  # closed again: nothing listens there
    out = tmp_path / "out"
    t0 = time.time()
    p = subprocess.Popen(CLI + ["run", "--scenario", "fast", "--duration", "4", "--out", str(out), "--quiet",
                                "--rerun-connect", f"rerun+http://127.0.0.1:{port}/proxy"],
                         stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    first = p.stderr.readline()
    t_line = time.time() - t0
    stdout, stderr = p.communicate(timeout=180)
    assert "cannot reach --rerun-connect" in first and "goes on headless" in first, first + stderr
    assert t_line < 5.0, t_line
    assert p.returncode == 0, stdout + stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["recording_source"] == "monitor" and s["steps"] == 80
    assert any(e["kind"] == "viewer_unreachable" for e in s["events"])


def test_a_dead_monitor_costs_the_run_nothing(tmp_path: Path) -> None:
    from teleop.shared.views.rerun_log import read_scalars

    out = tmp_path / "out"
    p = subprocess.Popen(CLI + ["run", "--scenario", "fast", "--duration", "6", "--out", str(out), "--quiet",
                                "--name", f"dm{os.getpid()}"], stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    pid = None
    deadline = time.time() + 60
    while pid is None and time.time() < deadline:
        r = subprocess.run(["pgrep", "-f", f"cli monitor .*--name dm{os.getpid()}"], capture_output=True, text=True,
                           check=False)
        pid = int(r.stdout.split()[0]) if r.stdout.strip() else None
        time.sleep(0.2)
    assert pid is not None
    while not (out / "parts" / "operator.json").exists() and time.time() < deadline:
        time.sleep(0.1)
    os.kill(pid, signal.SIGKILL)
    stdout, stderr = p.communicate(timeout=180)
    assert p.returncode == 0, stdout + stderr
    assert "the monitor exited" in stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 120 and s["max_abs_diff_vs_sim_m"] <= 1e-9 or s["ms"]["late"] + s["sm"]["late"] > 0
    assert s["recording_source"] == "traces"  # rebuilt from the processes' own traces
    rr = read_scalars(out / "recording.rrd")
    np.testing.assert_array_equal(rr["/positions/x_s"], np.load(out / "parts" / "slave.npz")["x_s"])
    assert len(rr["/tracking/error"]) == 120


def test_at_1_khz_the_monitor_pairs_tracking_from_telemetry_without_the_sample_streams(tmp_path: Path) -> None:
    """From 200 Hz up the monitor does not subscribe to the samples (the router would send every
    sample twice); the tracking error comes from the telemetry rows, the same values by step k."""
    import rerun as rr
    from teleop.shared.core.scenario import load as load_scenario
    from teleop.shared.views import monitor as mon_mod
    from teleop.shared.views.rerun_log import APP_ID, read_scalars

    assert mon_mod.reads_samples(0.05) and mon_mod.reads_samples(0.005) and not mon_mod.reads_samples(0.001)
    scen = load_scenario("lan-1khz")
    path = tmp_path / "m.rrd"
    rec = rr.RecordingStream(APP_ID, recording_id="t1khz")
    rec.set_sinks(rr.FileSink(str(path)))
    m = mon_mod.Monitor(rec, scen, ("operator", "slave"), None)
    assert not m.samples
    rng = np.random.default_rng(3)
    x_m, x_s = rng.normal(size=120), rng.normal(size=120)
    bufs = {r: TelemetryBuffer(r, scen.Ts, every=50) for r in ("operator", "slave")}
    items = []
    for k in range(120):  # the slave's rows first for some steps: pairing waits for either side
        for role, row in (("slave", {"x_s": x_s[k]}), ("operator", {"x_m": x_m[k]})):
            msg = bufs[role].add(k, row)
            if msg is not None:
                items.append((f"tel:{role}", msg, 0.0))
    items += [(f"tel:{r}", msg, 0.0) for r, b in bufs.items() if (msg := b.take()) is not None]
    m.handle(items)
    rec.flush()
    rec.disconnect()
    got = read_scalars(path)
    k = got.steps["/tracking/error"]
    assert sorted(k.tolist()) == list(range(120))
    np.testing.assert_array_equal(got["/tracking/error"], (x_s - x_m)[k])
    assert m.counts["samples"] == 0
