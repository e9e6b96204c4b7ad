"""The web viewer teleop run starts is the rerun binary itself: stopping it (or the orchestrator's
death) leaves no viewer behind. bin/rerun is a Python script that runs the binary as its child, so
stopping the script used to leave the binary serving as an orphan."""

from __future__ import annotations

import socket
import time
from pathlib import Path

from teleop.shared.views.viewers import start_viewer


def _procs_with(arg: str) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if arg in (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    out.append(int(d.name))
            except OSError:
                pass
    return out


def test_stopping_the_web_viewer_leaves_nothing_behind(tmp_path: Path) -> None:
    v = start_viewer("web", tmp_path / "viewer.log", bind="127.0.0.1")
    port = v.grpc_url.rsplit(":", 1)[1].split("/")[0]
    mine = _procs_with(f"--port {port} ")
    assert v.proc.pid in mine and len(mine) == 1, mine  # one process: the binary, no wrapper
    v.stop()
    time.sleep(0.5)
    assert _procs_with(f"--port {port} ") == []
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", int(port))) != 0
