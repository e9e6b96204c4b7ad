"""Rerun logging: what is written is what comes back, and processes share one recording."""

from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb
from teleop.shared.runtime.procs import stop_process
from teleop.shared.views import rerun_log as rl

RERUN = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")

BRIEF_PATHS = (
    ["/positions/x_m", "/positions/x_s", "/positions/x_m_pred",
     "/forces/F_h", "/forces/F_e", "/forces/F_e_felt",
     "/tracking/error", "/tracking/prediction_error",
     "/control/u_s", "/control/w", "/control/dw", "/control/e",
     "/clock/offset", "/clock/bound", "/clock/skew_ppm"]
    + [f"/network/{d}/{n}" for d in ("ms", "sm")
       for n in ("delay", "buffer_depth", "late", "lost", "duplicates", "rejected")]
    + [f"/timing/{r}/{n}" for r in ("operator", "channel", "slave") for n in ("period_error_ms", "missed")]
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _close(rec) -> None:
    rec.flush()
    rec.disconnect()


def test_entity_list_is_the_agreed_one() -> None:
    # plus the channel's own counters per direction, and what the monitor adds (issue 10)
    channel = {f"/network/{d}/channel_{c}" for d in ("ms", "sm") for c in ("dropped", "duplicated", "transit")}
    monitor = {"/positions/x_m_delayed", "/tracking/rms_error", "/control/e_mm", "/supervisor/slave_state",
               "/supervisor/operator_state", "/supervisor/felt_gain"}
    assert set(rl.ENTITIES) == set(BRIEF_PATHS) | channel | monitor
    assert all(name and len(color) == 3 for name, color in rl.STYLES.values())


def test_blueprint_builds() -> None:
    assert isinstance(rl.blueprint(), rrb.Blueprint)
    assert isinstance(rl.blueprint(window_s=10.0), rrb.Blueprint)


def test_the_scene_bounds_are_in_the_blueprint_as_sent(tmp_path: Path) -> None:
    """read_scene_bounds gives back the VisualBounds2D a blueprint was sent with. One blueprint per
    recording: of two sent back to back, Rerun keeps one or both, and which one varied between runs."""
    for i, x in enumerate(((-0.94, 1.25), (-0.94, 2.5))):
        rec = rl.open_recording(f"bounds{i}", save=tmp_path / f"b{i}.rrd", send_blueprint=False)
        rec.send_blueprint(rl.blueprint(ranges={"scene_x": x, "scene_y": (-0.45, 0.45)}))
        _close(rec)
        assert rl.read_scene_bounds(tmp_path / f"b{i}.rrd") == [(x, (-0.45, 0.45))]


def _logged_rows(n: int) -> list[dict[str, float | None]]:
    rows: list[dict[str, float | None]] = []
    for k in range(n):
        row: dict[str, float | None] = {
            "/positions/x_m": math.sin(0.1 * k),
            "/positions/x_s": 0.5 * k,
            "/network/ms/lost": float(k // 7),
        }
        if k % 3:  # missing key every third step
            row["/positions/x_m_pred"] = 1e-3 * k
        if k % 5 == 0:
            row["/positions/x_s"] = math.nan  # skipped
        if k == 11:
            row["/network/ms/lost"] = None  # skipped
        if k == 13:
            row["/positions/x_m"] = math.inf  # skipped
        rows.append(row)
    return rows


def _expected(rows: list[dict[str, float | None]], k0: int) -> dict[str, tuple[list[int], list[float]]]:
    exp: dict[str, tuple[list[int], list[float]]] = {}
    for i, row in enumerate(rows):
        for p, v in row.items():
            if v is not None and math.isfinite(v):
                ks, vs = exp.setdefault(p, ([], []))
                ks.append(k0 + i)
                vs.append(v)
    return exp


@pytest.mark.parametrize("spread", [True, False])
@pytest.mark.parametrize("batch", [1, 7, 20])
def test_trace_logger_roundtrip(tmp_path: Path, spread: bool, batch: int) -> None:
    path = tmp_path / "rt.rrd"
    Ts, k0 = 0.05, 100
    rec = rl.open_recording("rt-1", save=path)
    rows = _logged_rows(53)
    with rl.TraceLogger(rec, Ts, batch=batch, spread=spread) as log:
        for i, row in enumerate(rows):
            log.add(k0 + i, row)
            row["/positions/x_m"] = -99.0  # the logger must have copied the dict
    rec.disconnect()

    back = rl.read_scalars(path)
    assert back.recording_ids == {"rt-1"}
    assert back.application_ids == {"teleop-dgpc"}
    assert back.blueprints == 1
    exp = _expected(_logged_rows(53), k0)
    assert set(back) == set(exp)
    for p, (ks, vs) in exp.items():
        np.testing.assert_array_equal(back.steps[p], ks)
        np.testing.assert_array_equal(back[p], vs)  # exact: float64 all the way
        np.testing.assert_allclose(back.sim_time[p], np.array(ks) * Ts, rtol=0, atol=1e-12)
    assert back.styled >= set(exp)


def test_spread_sends_at_most_one_entity_per_add(tmp_path: Path) -> None:
    rec = rl.open_recording("spread", save=tmp_path / "s.rrd", send_blueprint=False)
    paths = list(rl.ENTITIES[:20])
    log = rl.TraceLogger(rec, 0.001, batch=20, spread=True, entities=paths)
    per_add = []
    for k in range(200):
        before = log.sends
        log.add(k, {p: float(k) for p in paths})
        per_add.append(log.sends - before)
    assert max(per_add) == 1 and sum(per_add) == 180  # the last batch is still queued
    log.close()
    assert log.sends == 200 and log.samples_sent == 200 * 20
    rec.disconnect()


def test_write_traces_roundtrip(tmp_path: Path) -> None:
    path = tmp_path / "sim.rrd"
    steps = np.arange(0, 1001)
    x = np.sin(steps * 0.01)
    pred = x.copy()
    pred[:20] = np.nan
    rec = rl.open_recording("sim-1", save=path)
    rl.write_traces(rec, steps, {"/positions/x_m": x, "/positions/x_m_pred": pred}, 0.05, chunk_rows=256)
    _close(rec)
    back = rl.read_scalars(path)
    np.testing.assert_array_equal(back["/positions/x_m"], x)
    np.testing.assert_array_equal(back.steps["/positions/x_m"], steps)
    np.testing.assert_array_equal(back.steps["/positions/x_m_pred"], steps[20:])
    with pytest.raises(ValueError):
        rl.write_traces(rec, steps, {"/positions/x_m": x[:-1]}, 0.05)


def test_two_streams_one_recording_after_merge(tmp_path: Path) -> None:
    """Operator and slave log separately with the shared recording id; the merged file is one recording."""
    a, b = tmp_path / "operator.rrd", tmp_path / "slave.rrd"
    k = np.arange(40)
    rec_a = rl.open_recording("shared-run", save=a)
    rec_b = rl.open_recording("shared-run", save=b, send_blueprint=False)
    rl.write_traces(rec_a, k, {"/positions/x_m": 0.01 * k, "/forces/F_h": 0.1 * k}, 0.05)
    rl.write_traces(rec_b, k, {"/positions/x_s": 0.02 * k}, 0.05)
    _close(rec_a)
    _close(rec_b)
    merged = tmp_path / "all.rrd"
    subprocess.run([RERUN, "rrd", "merge", str(a), str(b), "-o", str(merged)], check=True,
                   capture_output=True, timeout=60)
    back = rl.read_scalars(merged)
    assert back.recording_ids == {"shared-run"}
    assert back.application_ids == {"teleop-dgpc"}
    assert set(back) == {"/positions/x_m", "/forces/F_h", "/positions/x_s"}
    np.testing.assert_array_equal(back["/positions/x_s"], 0.02 * k)


def test_two_streams_join_a_headless_collector(tmp_path: Path) -> None:
    """`rerun --port P --save FILE` gathers several connected streams into one recording."""
    port = _free_port()
    out = tmp_path / "combined.rrd"
    env = dict(os.environ, RERUN_APP_ONLY="true")
    proc = subprocess.Popen([RERUN, "--port", str(port), "--save", str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while True:  # wait for the server to listen
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "rerun collector did not start"
                time.sleep(0.1)
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        k = np.arange(25)
        recs = [rl.open_recording("joined", connect=url, send_blueprint=(i == 0)) for i in range(2)]
        rl.write_traces(recs[0], k, {"/positions/x_m": 1.0 * k}, 0.05)
        rl.write_traces(recs[1], k, {"/positions/x_s": 2.0 * k}, 0.05)
        for r in recs:
            _close(r)
        time.sleep(1.0)  # let the collector write what it received
    finally:
        stop_process(proc, 10, signal.SIGINT)
    back = rl.read_scalars(out)
    assert back.recording_ids == {"joined"}
    np.testing.assert_array_equal(back["/positions/x_m"], 1.0 * k)
    np.testing.assert_array_equal(back["/positions/x_s"], 2.0 * k)


def test_no_sink_saves_to_default_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TELEOP_RRD_DIR", str(tmp_path / "recs"))
    rec = rl.open_recording("headless", role="slave")
    rl.write_traces(rec, np.arange(3), {"/control/u_s": np.ones(3)}, 0.05)
    _close(rec)
    path = tmp_path / "recs" / "headless-slave.rrd"
    assert path == rl.default_rrd_path("headless", "slave")
    np.testing.assert_array_equal(rl.read_scalars(path)["/control/u_s"], np.ones(3))


@pytest.mark.skipif(sys.platform != "linux", reason="display detection is Linux-specific")
def test_spawn_without_display_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="no display"):
        rl.open_recording("nodisplay", spawn=True)


def test_serve_web_serves_a_viewer_on_loopback_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The web viewer and its gRPC server listen on 127.0.0.1 (the SDK's serve_web_viewer binds
    0.0.0.0 whatever is asked, so the rerun executable serves it), and the printed URL works."""
    grpc_port, web_port = _free_port(), _free_port()
    rec = rl.open_recording("web", serve_web=True, save=tmp_path / "w.rrd", grpc_port=grpc_port,
                            web_port=web_port, log_dir=tmp_path)
    try:
        url = capsys.readouterr().err.split("web viewer at ")[1].split()[0]
        assert url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}")
        with urllib.request.urlopen(url, timeout=5) as r:
            assert r.status == 200
        socket.create_connection(("127.0.0.1", grpc_port), timeout=2).close()
        listen = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True, check=True).stdout
        for port in (grpc_port, web_port):
            local = [ln.split()[3] for ln in listen.splitlines() if ln.split()[3].endswith(f":{port}")]
            assert local == [f"127.0.0.1:{port}"], (port, local)
        assert (tmp_path / "viewer.log").exists()  # the viewer's own log, not the terminal
    finally:
        _close(rec)


def test_bad_arguments() -> None:
    # Both are checked before the stream is touched, so no recording is needed.
    with pytest.raises(ValueError, match="Ts"):
        rl.TraceLogger(None, 0.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="batch"):
        rl.TraceLogger(None, 0.05, batch=0)  # type: ignore[arg-type]


def test_demo_recording(tmp_path: Path) -> None:
    """The demo used for the viewer screenshot covers every agreed entity."""
    path = rl.write_demo(tmp_path / "demo.rrd", duration_s=5.0)
    back = rl.read_scalars(path)
    assert set(back) == set(BRIEF_PATHS)
    assert back.styled == set(BRIEF_PATHS)
    assert len(back["/positions/x_m"]) == 101


def test_viewer_screenshot(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The native viewer opens the demo with the blueprint and renders it (slow: software rendering),
    under an Xvfb of its own (installed when missing, as tests/test_browser.py does): no skip in CI."""
    from test_browser import _ensure_tools, _xvfb

    _ensure_tools()
    rrd = rl.write_demo(tmp_path / "demo.rrd")
    with _xvfb() as display:
        monkeypatch.setenv("DISPLAY", display)
        png = rl.screenshot(rrd, tmp_path / "shot.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 100_000
