"""`teleop run`: a local multi-process run. An embedded Zenoh router (this process, router mode),
then channel, slave and operator as separate OS processes; a live status line; a clean stop on
Ctrl-C or at the end; summary.json, figure.png and one recording.rrd."""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import msgpack

from .node import ctl_key, publish_start
from .protocol import Keys
from .session import SessionOptions, open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper-1", help="built-in name or TOML file")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: the scenario's)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/run-<scenario>)")
    p.add_argument("--name", default=None, help="session name (default: random)")
    p.add_argument("--channel-config", type=Path, default=None, help="impairments TOML ([ms], [sm])")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--playout-h", type=float, default=None, help="playout delay h at both ends (s)")
    p.add_argument("--no-channel", action="store_true", help="operator and slave talk directly")
    p.add_argument("--sample-key", type=Path, default=None, metavar="FILE",
                   help="authenticate samples end to end (HMAC key for operator and slave)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--viewer", action="store_true", help="spawn the native Rerun viewer, live")
    g.add_argument("--serve-web", action="store_true", help="serve the browser viewer and print its URL")
    g.add_argument("--connect", dest="rerun_url", default=None, metavar="URL",
                   help="stream to a Rerun viewer that runs elsewhere (rerun+http://HOST:PORT/proxy)")
    p.add_argument("--port", type=int, default=None, help="router port on 127.0.0.1 (default: a free one)")
    p.add_argument("--quiet", action="store_true", help="no live status line")


class Status:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.last: dict[str, dict] = {}
        self.x_m: dict[int, float] = {}

    def on_sample(self, sample: Any) -> None:
        try:
            m = msgpack.unpackb(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - status is informational
            return
        with self.lock:
            role = m.get("role", "?")
            if m.get("state") == "done":  # keep the last running numbers on the status line
                self.last.setdefault(role, {})["state"] = "done"
            else:
                self.last[role] = m
            if m.get("role") == "operator" and "x_m" in m:
                self.x_m[int(m["n"])] = float(m["x_m"])

    def ready(self, roles: list[str]) -> bool:
        with self.lock:
            return all(self.last.get(r, {}).get("state") in ("ready", "running") for r in roles)

    def line(self, Ts: float) -> str:
        with self.lock:
            op, sl = self.last.get("operator", {}), self.last.get("slave", {})
            n = sl.get("n")
            err = ""
            if n is not None and n in self.x_m and "x_s" in sl:
                err = f"err {1e3 * (sl['x_s'] - self.x_m[n]):+7.1f} mm"
            d_ms = sl.get("delay")
            d_sm = op.get("delay")
            fmt = (lambda v: f"{1e3 * v:6.1f}" if isinstance(v, float) else "   -  ")
            return (f"t {0 if n is None else n * Ts:6.2f} s  {err:17s} delay m->s {fmt(d_ms)} ms "
                    f"s->m {fmt(d_sm)} ms  late/lost m->s {sl.get('late', 0)}/{sl.get('lost', 0)} "
                    f"s->m {op.get('late', 0)}/{op.get('lost', 0)}")


def _child_cmd(role: str, a: argparse.Namespace, endpoint: str, name: str, parts: Path, rid: str,
               rerun_url: str | None) -> list[str]:
    cmd = [sys.executable, "-m", "teleop.shared.cli", role, "--scenario", str(a.scenario), "--name", name,
           "--out", str(parts), "--recording-id", rid, "--mode", "client", "--connect", endpoint]
    if a.duration is not None:
        cmd += ["--duration", str(a.duration)]
    if rerun_url:
        cmd += ["--rerun-connect", rerun_url]
    if a.playout_h is not None and role != "channel":
        cmd += ["--playout-h", str(a.playout_h)]
    if a.no_channel:
        cmd += ["--direct"]
    if a.sample_key is not None and role != "channel":
        cmd += ["--sample-key", str(a.sample_key)]
    if role == "channel":
        cmd += ["--seed", str(a.seed)]
        if a.channel_config is not None:
            cmd += ["--channel-config", str(a.channel_config)]
    return cmd


def run(a: argparse.Namespace) -> int:
    from .scenario import load

    scen = load(a.scenario)
    if a.duration is not None:
        from dataclasses import replace

        scen = replace(scen, duration=a.duration)
    out = Path(a.out or f"out/run-{scen.name}")
    parts = out / "parts"
    if parts.exists():
        shutil.rmtree(parts)
    parts.mkdir(parents=True)
    name = a.name or f"run{uuid.uuid4().hex[:8]}"
    rid = f"teleop-{name}"
    port = a.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    roles = ["slave", "operator"] + ([] if a.no_channel else ["channel"])
    rerun_url = _rerun_sink(a, rid)
    keys = Keys(name)
    status = Status()
    procs: dict[str, subprocess.Popen] = {}
    interrupted = False
    t_wall0 = time.time()
    with open_session(SessionOptions(mode="router", listen=[endpoint]), "router") as router:
        sub = router.declare_subscriber(f"{keys.prefix}/status/*", status.on_sample)
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # children get SIGINT from the tty too
        try:
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            for role in roles:
                log = open(parts / f"{role}.log", "w")  # noqa: SIM115 - closed with the process
                procs[role] = subprocess.Popen(_child_cmd(role, a, endpoint, name, parts, rid, rerun_url),
                                               stdout=log, stderr=subprocess.STDOUT, env=env,
                                               start_new_session=True)
            signal.signal(signal.SIGINT, old)
            deadline = time.time() + 60
            while not status.ready(roles):
                _check_children(procs, parts)
                if time.time() > deadline:
                    raise RuntimeError("the processes did not become ready within 60 s; see " + str(parts))
                time.sleep(0.1)
            publish_start(router, keys, scen.steps, leader="orchestrator")
            end = time.time() + scen.duration + 60
            while any(p.poll() is None for p in procs.values()):
                if time.time() > end:
                    raise RuntimeError("run did not finish in time")
                if not a.quiet:
                    _status(status.line(scen.Ts))
                time.sleep(0.25)
        except KeyboardInterrupt:
            interrupted = True
            print("\ninterrupted: stopping the processes", file=sys.stderr)
            router.put(ctl_key(keys), msgpack.packb({"cmd": "stop"}))
        finally:
            _stop_all(procs)
            sub.undeclare()
    if not a.quiet:
        _status(status.line(scen.Ts))
        print(file=sys.stderr)
    rcs = {r: p.returncode for r, p in procs.items()}
    if any(rc != 0 for rc in rcs.values()) and not interrupted:
        for r, rc in rcs.items():
            if rc != 0:
                print(f"{r} exited with {rc}; last lines of {parts / (r + '.log')}:", file=sys.stderr)
                print("".join((parts / f"{r}.log").read_text().splitlines(True)[-15:]), file=sys.stderr)
        return 1
    from .summary import assemble, print_table

    if not all((parts / f"{r}.json").exists() for r in ("operator", "slave")):
        print("stopped before the run started: no summary", file=sys.stderr)
        return 130 if interrupted else 1
    summary = assemble(out, scen, rid, channel=not a.no_channel, wall_s=time.time() - t_wall0)
    print_table(summary)
    print(f"wrote {out}/summary.json, {out}/figure.png, {out}/recording.rrd")
    if a.serve_web and not interrupted:
        print("the web viewer keeps serving this run; Ctrl-C to stop", file=sys.stderr)
        with contextlib.suppress(KeyboardInterrupt):
            threading.Event().wait()
    return 130 if interrupted else 0


def _rerun_sink(a: argparse.Namespace, rid: str) -> str | None:
    if a.rerun_url:
        return a.rerun_url
    if a.viewer or a.serve_web:
        import rerun as rr

        port = free_port()
        rr.init("teleop-dgpc", recording_id=rid)  # without a global recording spawn() is ignored
        if a.viewer:
            if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
                raise ValueError("--viewer needs a display (DISPLAY is not set): use --serve-web, "
                                 "--connect URL, or open the saved recording.rrd with `rerun` later")
            from .rerun_log import _rerun_executable

            rr.spawn(port=port, connect=False, hide_welcome_screen=True, executable_path=_rerun_executable())
            url = f"rerun+http://127.0.0.1:{port}/proxy"
            rr.send_blueprint(blueprint_for_live())
            return url
        url = rr.serve_grpc(grpc_port=port)
        web_port = free_port()
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=url)
        from urllib.parse import quote

        print(f"rerun web viewer: http://127.0.0.1:{web_port}/?url={quote(url, safe='')}", file=sys.stderr)
        return url
    return None


def blueprint_for_live():
    from .rerun_log import blueprint

    return blueprint(window_s=20.0)


def _status(line: str) -> None:
    if sys.stderr.isatty():
        print("\r" + line, end="", file=sys.stderr, flush=True)


def _check_children(procs: dict[str, subprocess.Popen], parts: Path) -> None:
    for r, p in procs.items():
        if p.poll() is not None:
            tail = "".join((parts / f"{r}.log").read_text().splitlines(True)[-5:])
            raise RuntimeError(f"{r} exited early with {p.returncode}:\n{tail}")


def _stop_all(procs: dict[str, subprocess.Popen], grace_s: float = 10.0) -> None:
    """SIGTERM what still runs, wait, then SIGKILL: no orphans."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    t_end = time.time() + grace_s
    for p in procs.values():
        try:
            p.wait(max(0.1, t_end - time.time()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


__all__ = ["add_arguments", "free_port", "run"]
