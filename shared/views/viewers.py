"""Viewer child processes and URL checks, without importing rerun (the orchestrator uses them too).

`start_viewer` runs the `rerun` executable: the web hub (`rerun --serve-web`, which honours
``--bind``; the SDK's own `serve_web_viewer` binds 0.0.0.0 whatever is asked) or the native viewer,
niced, with its output in a log file, never in the teleop terminal.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from ..runtime.procs import stop_process


def _has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _rerun_executable() -> str:
    """The viewer binary itself. bin/rerun is a Python script that runs it as a child
    (subprocess.call), so stopping or PR_SET_PDEATHSIG on the script left the viewer running as an
    orphan (seen after every --serve-web run): start the binary the script would start."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    # The venv's bin/ is often not on PATH when a process is started by its full path.
    found = shutil.which("rerun")
    if found:
        return found
    local = Path(sys.executable).parent / "rerun"
    if local.exists():
        return str(local)
    raise RuntimeError("the `rerun` viewer executable (pip install rerun-sdk) is not on PATH")


def probe_url(url: str, timeout_s: float = 2.0) -> str | None:
    """None if the gRPC URL's host:port accepts TCP within timeout_s, else why not (one line)."""
    import socket
    from urllib.parse import urlparse

    u = urlparse(url.replace("rerun+", "", 1))
    if not u.hostname:
        return f"{url!r} is not a URL like rerun+http://HOST:PORT/proxy"
    port = u.port or (443 if u.scheme == "https" else 9876)
    try:
        socket.create_connection((u.hostname, port), timeout=timeout_s).close()
    except OSError as e:
        return f"{u.hostname}:{port} does not answer ({e.strerror or e})"
    return None


@dataclass
class Viewer:
    """A viewer child process: the native viewer or the web hub (`rerun --serve-web`)."""

    proc: Any
    grpc_url: str  # where the monitor streams
    web_url: str | None  # what a browser opens (the web hub)
    log: Path

    def stop(self, timeout_s: float = 5.0) -> None:
        stop_process(self.proc, timeout_s)


def _free_port(bind: str) -> int:
    import socket

    with socket.socket() as s:
        s.bind((bind if bind not in ("0.0.0.0", "::") else "127.0.0.1", 0))
        return s.getsockname()[1]


def start_viewer(kind: str, log: Path, *, bind: str = "127.0.0.1", grpc_port: int | None = None,
                 web_port: int | None = None, nice: int = 10, timeout_s: float = 20.0,
                 detach: bool = False, preexec: Any = None) -> Viewer:
    """Start ``kind`` = "web" (`rerun --serve-web`: gRPC server + web viewer, both on ``bind``) or
    "native" (the desktop viewer; needs a display) as a child, niced, its output in ``log``, and wait
    until its gRPC port listens. The SDK's own `serve_web_viewer` binds 0.0.0.0 whatever is asked,
    so the web viewer is served by the `rerun` executable, which honours ``--bind``."""
    import socket
    import subprocess

    if kind == "native" and not _has_display():
        raise RuntimeError("--viewer needs a display (DISPLAY is not set): use --serve-web or --connect URL")
    grpc_port = grpc_port or _free_port(bind)
    cmd = [_rerun_executable(), "--bind", bind, "--port", str(grpc_port)]
    web_url = None
    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    grpc_url = f"rerun+http://{host}:{grpc_port}/proxy"
    if kind == "web":
        web_port = web_port or _free_port(bind)
        cmd += ["--serve-web", "--web-viewer-port", str(web_port), "--server-memory-limit", "25%"]
        web_url = f"http://{host}:{web_port}/?url={quote(grpc_url, safe='')}"
    else:
        cmd += ["--hide-welcome-screen", "--expect-data-soon"]
    if nice and shutil.which("nice"):
        cmd = ["nice", "-n", str(nice), *cmd]
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, RERUN_APP_ONLY="true")
    with open(log, "ab") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                start_new_session=detach,
                                preexec_fn=preexec)  # noqa: PLW1509 - the caller's PR_SET_PDEATHSIG only
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection((host, grpc_port), timeout=0.2).close()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                with contextlib.suppress(Exception):
                    proc.kill()
                tail = log.read_text(errors="replace")[-400:]
                raise RuntimeError(f"the {kind} viewer did not start (see {log}): {tail}") from None
            time.sleep(0.1)
    return Viewer(proc, grpc_url, web_url, log)
