"""The web viewer in a real browser: `teleop run --serve-web` with Chromium (Debian's package, under
Xvfb, driven by Playwright) open on the printed URL from the start.

What is asserted, not trusted to the screenshot: the page loaded the viewer from the printed URL
(127.0.0.1, the default bind), the browser itself fetched the recording from the gRPC server the
URL names (responses with a body), the screenshot is not blank, and the recording the monitor
wrote holds the live tracking error and the spatial scene for the whole run. Installs what it
needs when missing (apt-get chromium xvfb mesa-vulkan-drivers; pip playwright), as
tests/test_clockstep.py does with faketime: it never skips.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from teleop.shared.runtime.procs import stop_process

ROOT = Path(__file__).resolve().parent.parent
DOCS_SHOT = ROOT / "docs" / "figures" / "monitor-web.png"


def _ensure_tools() -> str:
    if not (shutil.which("chromium") and shutil.which("Xvfb")):
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run(["apt-get", "update", "-q"], check=False, capture_output=True, env=env, timeout=600)
        subprocess.run(["apt-get", "install", "-y", "-q", "chromium", "xvfb", "mesa-vulkan-drivers"], check=True,
                       capture_output=True, env=env, timeout=1200)
    try:
        import playwright  # noqa: F401
    except ImportError:
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "playwright"], check=True, timeout=600)
    return shutil.which("chromium") or "/usr/bin/chromium"


def _free_display() -> int:
    for n in range(120, 200):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            return n
    raise RuntimeError("no free X display number")


@contextlib.contextmanager
def _xvfb():
    n = _free_display()
    p = subprocess.Popen(["Xvfb", f":{n}", "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 20
        while not Path(f"/tmp/.X11-unix/X{n}").exists():
            assert p.poll() is None and time.time() < deadline, "Xvfb did not start"
            time.sleep(0.1)
        yield f":{n}"
    finally:
        stop_process(p, 10)


class _Lines:
    """The orchestrator's stderr, read on a thread of its own (a pipe that fills would block it)."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self.t = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self.t.start()

    def _run(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match:
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            for line in list(self.lines):
                if m := re.search(pattern, line):
                    return m
            time.sleep(0.05)
        raise AssertionError(f"{pattern!r} not seen within {timeout_s} s: {self.text()[-2000:]}")

    def text(self) -> str:
        return "".join(self.lines)


def test_web_viewer_in_chromium_gets_live_data(tmp_path: Path) -> None:
    chromium = _ensure_tools()
    from playwright.sync_api import sync_playwright
    from teleop.shared.views.rerun_log import read_scalars

    out = tmp_path / "run"
    name = f"web{os.getpid()}"
    duration = 12.0
    with _xvfb() as display:
        env = dict(os.environ, DISPLAY=display, PYTHONUNBUFFERED="1")
        p = subprocess.Popen([sys.executable, "-m", "teleop.shared.cli", "run", "--scenario", "fast", "--duration",
                              str(duration), "--serve-web", "--out", str(out), "--quiet", "--name", name,
                              # as one watches a run (docs/rerun.md); a hold under load must not end the test
                              "--realtime", "--allow-hold"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        err = _Lines(p.stderr)
        try:
            m = err.wait_for(r"rerun web viewer: (http://\S+)", 60)
            url = m.group(1)
            assert url.startswith("http://127.0.0.1:"), url  # the default bind, and the URL that works
            grpc_port = int(re.search(r"127\.0\.0\.1%3A(\d+)", url).group(1))
            bodies: list[int] = []
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=chromium, headless=False, env=env,
                                             args=["--no-sandbox", "--window-size=1600,1000", "--use-gl=angle",
                                                   "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
                page = browser.new_page(viewport={"width": 1600, "height": 1000})

                # the browser's own network readout (DevTools protocol): bytes of the gRPC stream it received
                cdp = page.context.new_cdp_session(page)
                cdp.send("Network.enable")
                ids: set[str] = set()

                def on_resp(e: dict) -> None:
                    if f":{grpc_port}/" in e["response"]["url"] and "ReadMessages" in e["response"]["url"]:
                        ids.add(e["requestId"])

                def on_data(e: dict) -> None:
                    if e["requestId"] in ids:
                        bodies.append(int(e.get("dataLength") or 0))

                cdp.on("Network.responseReceived", on_resp)
                cdp.on("Network.dataReceived", on_data)
                page.goto(url, wait_until="load", timeout=60_000)
                assert page.locator("canvas").count() >= 1
                # the run: data streams in while it goes on
                err.wait_for(r"keeps serving this run", duration + 120)
                shot = tmp_path / "web.png"
                for _ in range(int(os.environ.get("TELEOP_BROWSER_SHOTS", "1"))):  # more: let the viewer catch up
                    time.sleep(3.0)  # let the software-rendered viewer draw the last frames
                    page.screenshot(path=str(shot))
                browser.close()
        finally:
            stop_process(p, 30, signal.SIGINT)
    assert p.returncode in (0, 130), err.text()[-3000:]
    # the browser fetched the recording from the gRPC server itself
    print(f"the browser received {sum(bodies)} bytes of the gRPC stream in {len(bodies)} chunks")
    assert bodies and sum(bodies) > 10_000, bodies
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)
    assert img.shape[0] >= 900 and img.shape[1] >= 1500
    assert float(img[..., :3].std()) > 0.03, "blank screenshot"  # a drawn viewer, not an empty page
    if os.environ.get("TELEOP_UPDATE_FIGURES"):
        shutil.copy(shot, DOCS_SHOT)
    # what the viewer was fed: the live tracking error and the scene, for the whole run
    rr = read_scalars(out / "recording.rrd")
    steps = round(duration / 0.05)
    assert len(rr["/tracking/error"]) >= steps - 5
    x_s = np.load(out / "parts" / "slave.npz")["x_s"]
    x_m = np.load(out / "parts" / "operator.npz")["x_m"]
    k = rr.steps["/tracking/error"]
    k = k[k < len(x_s)]
    np.testing.assert_allclose(rr["/tracking/error"][: len(k)], x_s[k] - x_m[k], rtol=0, atol=1e-12)
    from rerun.chunk import RrdReader

    rd = RrdReader(out / "recording.rrd")
    ents = {c.entity_path for st in rd.recordings() for c in rd.stream(store=st).collect().stream()}
    assert {"/scene/master", "/scene/slave", "/scene/environment", "/scene/master_received",
            "/scene/master_forces"} <= ents
    left = subprocess.run(["pgrep", "-f", "--", f"--name {name}"], capture_output=True, text=True, check=False)
    assert left.stdout.strip() == "", "orphan processes: " + left.stdout
