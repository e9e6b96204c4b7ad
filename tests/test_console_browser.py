"""A person at the console, played by Playwright in the real Chromium (under Xvfb, as
tests/test_browser.py): a real distributed paper-1 run (`teleop run --console`, router, channel,
slave, operator as OS processes, sealed), the page dragged along a scripted path.

Asserted, from the run's own results: the slave follows the dragged hand (bounds below), the felt
force rises as the slave moves into its environment and is the slave's F_e played out h later, the
page draws the handle where the operator's master is, a delay slider change reaches the channel (its
"changes" and the run's events), closing the page makes F_h 0 within fade_s + Ts (+ the close's own
detection), a second page takes control and stops the run with the Stop button, and the recorded run
replays offline to 1e-9 (`teleop sim --replay`). The latencies (pointer event to the tick that uses
it, master state to the page's drawing of it) are printed: docs/console.md quotes them.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from teleop.shared.runtime.procs import stop_process
from test_browser import _ensure_tools, _Lines, _xvfb

ROOT = Path(__file__).resolve().parent.parent
SHOT = ROOT / "docs" / "figures" / "console.png"
AMP, PERIOD, DRIVE_S = 0.25, 10.0, 18.0  # the scripted hand: a calm 0.25 m sway, 10 s period, for 18 s


def _path(t: float) -> float:
    return AMP * math.sin(2 * math.pi * t / PERIOD)


def _drive(page) -> dict:
    """Drag the handle along the path as a person's mouse does (a move every ~16 ms); check the drawing
    along the way; move a slider mid-way."""
    c = page.locator("#scene").bounding_box()
    y = c["y"] + c["height"] * 0.28  # on the master's rail (top)
    px0, px1 = (page.evaluate("x => window.teleopConsole.xToPx(x)", x) for x in (0.0, 1.0))
    x_px = lambda x: c["x"] + px0 + (px1 - px0) * x  # the page's own (linear) scale
    page.mouse.move(x_px(0.0), y)
    page.mouse.down()
    # the moves through the browser's input pipeline (DevTools Input, what page.mouse uses), each with
    # the time its position was taken, as a real mouse's event carries the time of the hardware event
    cdp = page.context.new_cdp_session(page)
    t0 = time.time()
    drawn, slid, i = [], False, 0
    while (t := (now := time.time()) - t0) < DRIVE_S:
        cdp.send("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": x_px(_path(t)), "y": y, "button": "left",
                                              "buttons": 1, "timestamp": now})
        i += 1
        if not slid and t > DRIVE_S / 2:  # the ms delay from 0.75 s down to 0.5 s (within h: no sample late)
            page.eval_on_selector("#net-ms-delay_s", "e => { e.value = '0.5'; e.dispatchEvent(new Event('change')) }")
            slid = True
        if i % 8 == 0:
            d = page.evaluate("() => window.teleopConsole.drawn")
            if d is not None:
                drawn.append(d | {"px_expected": page.evaluate("x => window.teleopConsole.xToPx(x)", d["x_m"])})
        page.wait_for_timeout(12)
    return {"drawn": drawn, "t_close": None}


def test_a_person_drives_the_master_from_the_page(tmp_path: Path) -> None:
    chromium = _ensure_tools()
    from playwright.sync_api import sync_playwright

    out = tmp_path / "run"
    name = f"console{os.getpid()}"
    # the network 0.75 s each way under the 1 s playout: 250 ms of slack, so a browser drawing in software
    # on two cores cannot make a sample late (a late sample is a fault the offline replay cannot know;
    # the suite's run saw 3 late with 150 ms, in a 270 ms stall)
    net = tmp_path / "net.toml"
    net.write_text("[ms]\ndelay_s = 0.75\n[sm]\ndelay_s = 0.75\n")
    with _xvfb() as display:
        env = dict(os.environ, DISPLAY=display, PYTHONUNBUFFERED="1")
        p = subprocess.Popen([sys.executable, "-m", "teleop.shared.cli", "run", "--scenario", "paper-1", "--console",
                              "--console-port", "0", "--out", str(out), "--quiet", "--name", name,
                              "--channel-config", str(net)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        err = _Lines(p.stderr)
        try:
            url = err.wait_for(r"console at (http://\S+)", 90).group(1)
            assert url.startswith("http://127.0.0.1:"), url
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=chromium, headless=False, env=env,
                                             args=["--no-sandbox", "--window-size=1400,1000"])
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(url, wait_until="load", timeout=60_000)
                page.wait_for_function("() => window.teleopConsole.state !== null && window.teleopConsole.state.n > 40",
                                       timeout=90_000)  # the run is under way (and 2 s of it at rest)
                assert page.evaluate("() => window.teleopConsole.role") == "control"
                drive = _drive(page)
                page.screenshot(path=str(tmp_path / "console.png"))
                drive["t_close"] = time.time()
                page.close()  # the hand still holds the handle: closing the page is the let-go
                time.sleep(3.0)
                viewer = browser.new_page(viewport={"width": 1400, "height": 1000})
                viewer.goto(url, wait_until="load", timeout=60_000)
                viewer.wait_for_function("() => window.teleopConsole.role === 'control'", timeout=20_000)
                viewer.click("#stop")
                err.wait_for(r"stopped from the console", 30)
                browser.close()
            assert not errors, errors
            p.wait(timeout=180)
        finally:
            stop_process(p, 30, signal.SIGINT)
    assert p.returncode == 0, err.text()[-3000:]
    if os.environ.get("TELEOP_UPDATE_FIGURES"):
        shutil.copy(tmp_path / "console.png", SHOT)
    _check_results(out, drive)


def _check_results(out: Path, drive: dict) -> None:
    parts = out / "parts"
    summary = json.loads((out / "summary.json").read_text())
    op, ch = json.loads((parts / "operator.json").read_text()), json.loads((parts / "channel.json").read_text())
    top, tsl = np.load(parts / "operator.npz"), np.load(parts / "slave.npz")
    Ts, epoch, d = 0.05, op["epoch"], op["d"]
    cons = op["console"]
    print("pointer event -> tick that uses it (ms):", {k: cons["pointer_latency_ms"][k] for k in ("n", "median", "p99")})
    print("master state -> page drawing (ms):", {k: cons["draw_latency_ms"][k] for k in ("n", "median", "p99")})
    print("refused:", cons["refused"], "tracking:", {k: summary[k] for k in ("rms_error_m", "max_abs_u_s_N")
                                                      if k in summary})
    assert op["operator_model"] == "console" and op["stopped_by_person"] and summary["operator_model"] == "console"
    assert not summary["partial"], summary["short"]
    # the hand was held along the path: x_hand recorded, and the slave followed it
    x_hand, x_s, x_m = top["x_int"], tsl["x_s"], top["x_m"]
    held = np.flatnonzero(np.isfinite(x_hand))
    assert held.size > 0.8 * DRIVE_S / Ts
    win = held[held > held[0] + round(3.0 / Ts)]  # after the first h and the grasp
    rms_hand = float(np.sqrt(np.mean((x_s[win] - x_hand[win]) ** 2)))
    rms_master = float(np.sqrt(np.mean((x_s[win] - x_m[win]) ** 2)))
    print(f"rms x_s - x_hand {rms_hand:.3f} m, rms x_s - x_m {rms_master:.3f} m over {win.size} steps")
    assert np.ptp(x_s[win]) > 1.2 * AMP  # it moved with the hand, both ways
    assert rms_hand < 0.15 and rms_master < 0.15
    # the felt force: the slave's F_e played out h later, rising as the slave moves into its environment
    F_felt, F_e = top["F_e_felt"], tsl["F_e"]
    n = np.arange(d, min(len(F_felt), len(F_e) + d))
    live = n[top["state"][n] == 0]  # tracking (no concealment or fade)
    np.testing.assert_allclose(F_felt[live], F_e[live - d], rtol=0, atol=1e-12)
    rest = np.max(np.abs(F_felt[d: held[0]])) if held[0] > d else 0.0
    assert np.max(np.abs(F_felt[win])) > max(10 * rest, 0.02)
    # the page drew the handle where the operator's master was
    drawn = [x for x in drive["drawn"] if x["n"] < len(x_m)]
    assert len(drawn) > 50
    for x in drawn:
        assert x["x_m"] == x_m[x["n"]], x
        assert abs(x["px"] - x["px_expected"]) < 1.0, x
    # the slider's change reached the channel, applied from a stated step, and is in the events
    assert [(c["dir"], c["setting"]["delay_s"]) for c in ch["changes"]] == [("ms", 0.5)]
    assert summary["ms"]["late"] == 0 and summary["sm"]["late"] == 0
    kinds = [e["kind"] for e in summary["events"]]
    assert "net_request" in kinds and "net_change" in kinds and "hand_grasp" in kinds and "hand_letgo" in kinds
    # closing the page: F_h 0 within fade_s + Ts of the close (+ 0.1 s for the close to be seen)
    n_close = math.ceil((drive["t_close"] - epoch) / Ts)
    F_h = top["F_h"]
    assert np.any(F_h[max(0, n_close - 20):n_close] != 0.0)  # the hand was pulling when the page closed
    n_zero = n_close + math.ceil((0.5 + Ts + 0.1) / Ts)
    assert np.all(F_h[n_zero:] == 0.0), F_h[n_close:n_zero + 5]
    # bounded: never beyond the coupling's limit, the actuator within its own
    assert np.max(np.abs(F_h)) <= 20.0 + 1e-9 and np.max(np.abs(tsl["u_s"])) <= 10.0 + 1e-9
    # the recorded run replays offline: the summary's own check and teleop sim --replay
    assert summary["max_abs_diff_vs_sim_same_faults_m"] is not None
    assert summary["max_abs_diff_vs_sim_same_faults_m"] <= 1e-9
    r = subprocess.run([sys.executable, "-m", "teleop.shared.cli", "sim", "--replay", str(out)], capture_output=True,
                       text=True, timeout=300, check=True)
    doc = json.loads(r.stdout)
    assert doc["live_changes"] == 1 and doc["max_abs_diff_x_s_m"] <= 1e-9, doc
    assert (out / "force.csv").exists()


def test_the_page_runs_in_firefox(tmp_path: Path) -> None:
    """The console page in the other engine (Firefox ESR, headless): it connects, takes the states
    and draws them (its `drawn` reports reach the server), with nothing refused. Playwright drives only
    its own Firefox build, so this is Firefox's own headless screenshot mode on a server fed states."""
    import threading

    from teleop.operator.console import ConsoleServer
    from teleop.shared.core.hand import CouplingConfig

    ff = shutil.which("firefox-esr") or shutil.which("firefox")
    if ff is None:
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run(["apt-get", "install", "-y", "-q", "firefox-esr"], check=True, capture_output=True, env=env,
                       timeout=1200)
        ff = shutil.which("firefox-esr")
    net = {"delay_s": 1.0, "jitter_s": 0.0, "loss": 0.0}
    hello = {"rail": [-1.5, 1.5], "K_c": 100, "B_c": 10, "F_max": 20, "u_max": 10, "stale_s": 1.5, "fade_s": 0.5,
             "key_speed": 0.5, "Ts": 0.05, "viewer_url": None, "net": {"ms": net, "sm": net},
             "net_limits": {"delay_s": [0, 5], "jitter_s": [0, 1], "loss": [0, 0.9]}, "net_control": True,
             "env": {"K_e": 0.1, "x_e": 0.0}, "controller": "dgpc-qp", "duration_s": None}
    srv = ConsoleServer(CouplingConfig(), hello, port=0)
    url = srv.start()
    done = threading.Event()

    def feed() -> None:
        n = 0
        while not done.wait(0.05):
            x = 0.4 * math.sin(n * 0.05)
            srv.publish({"type": "state", "n": n, "t": n * 0.05, "t_wall": time.time(), "x_m": x, "v_m": 0.0,
                         "x_hand": x + 0.05, "F_h": 5.0, "F_felt": 0.04, "x_s": 0.9 * x, "F_e": 0.04, "u_s": 3.0,
                         "u_sat": False, "hand": "held", "sup": "TRACKING", "net": {"ms": net, "sm": net},
                         "ended": False})
            n += 1

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        env = dict(os.environ, HOME=str(tmp_path), MOZ_HEADLESS="1")
        r = subprocess.run([ff, "--headless", "--window-size=1400,1000", "--screenshot", str(tmp_path / "ff.png"), url],
                           check=False, capture_output=True, text=True, timeout=180, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        deadline = time.time() + 5
        while srv.drawn is None and time.time() < deadline:
            time.sleep(0.1)
    finally:
        done.set()
        th.join(5)
        srv.close()
    assert srv.pages >= 1 and srv.drawn is not None and srv.draw_latency_ms.n >= 1
    assert not any(srv.refused.values()), srv.refused
    assert (tmp_path / "ff.png").stat().st_size > 10_000
