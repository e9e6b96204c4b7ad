"""Launch the roles as separate processes the way a multi-host deployment does (router + three
processes started by hand, the operator leading the start), each behind an optional command prefix
(`ip netns exec NS`, `faketime ...`). Used by the multi-host tests."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from teleop.shared.runtime.procs import stop_process

CLI = [sys.executable, "-m", "teleop.shared.cli"]


def run_roles(tmp: Path, *, router_listen: str, connect: str, name: str, scenario: str = "fast",
              duration: float | None = None, prefix: dict[str, list[str]] | None = None,
              extra: dict[str, list[str]] | None = None, channel: bool = True,
              timeout: float = 150) -> dict:
    from teleop.shared.commands.summary import assemble
    from teleop.shared.core.scenario import load

    prefix = prefix or {}
    extra = extra or {}
    out = tmp / "out"
    parts = out / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    procs: dict[str, subprocess.Popen] = {}
    logs = {}

    def start(role: str, cmd: list[str]) -> None:
        logs[role] = open(parts / f"{role}.log", "w")  # noqa: SIM115
        procs[role] = subprocess.Popen(prefix.get(role, []) + cmd, stdout=logs[role], stderr=subprocess.STDOUT)

    try:
        start("router", CLI + ["router", "--listen", router_listen] + extra.get("router", []))
        deadline = time.time() + 30
        while "listening" not in (parts / "router.log").read_text():
            if procs["router"].poll() is not None or time.time() > deadline:
                raise RuntimeError("router did not start: " + (parts / "router.log").read_text())
            time.sleep(0.1)
        common = ["--scenario", scenario, "--name", name, "--out", str(parts), "--mode", "client",
                  "--connect", connect, "--recording-id", f"teleop-{name}"]
        if duration is not None:
            common += ["--duration", str(duration)]
        if not channel:
            common += ["--direct"]
        if not any("--insecure" in x or "--sample-key" in x for x in extra.values()):
            from teleop.shared.core.auth import keygen  # sealed, as a deployment: one key file for the run

            common += ["--sample-key", str(keygen(parts / "sample.key"))]
        roles = ["slave", "operator"] + (["channel"] if channel else [])
        for role in roles:
            cmd = CLI + [role] + common + extra.get(role, [])
            if role == "operator":
                cmd += ["--lead"]
            start(role, cmd)
        t_end = time.time() + timeout
        for role in roles:
            procs[role].wait(max(1.0, t_end - time.time()))
        rcs = {r: procs[r].returncode for r in roles}
        if any(rcs.values()):
            raise RuntimeError(f"exit codes {rcs}: " + "\n".join(
                f"--- {r}\n" + (parts / f"{r}.log").read_text()[-2000:] for r in roles))
    finally:
        for p in procs.values():
            stop_process(p, 10)
        for f in logs.values():
            f.close()
    scen = load(scenario)
    if duration is not None:
        from dataclasses import replace

        scen = replace(scen, duration=duration)
    s = assemble(out, scen, f"teleop-{name}", channel=channel)
    s["_parts"] = parts
    s["_slave"] = json.loads((parts / "slave.json").read_text())
    s["_operator"] = json.loads((parts / "operator.json").read_text())
    return s
