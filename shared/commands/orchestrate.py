"""`teleop run`: a local multi-process run. An embedded Zenoh router (this process, router mode),
then the monitor (`teleop monitor`, the only process that imports rerun; it writes recording.rrd
and feeds the viewer), channel, slave and operator as separate OS processes; a live status line; a
clean stop on Ctrl-C, SIGTERM, SIGHUP or at the end; summary.json, figure.png and one recording.rrd.

The monitor is started first and the run starts only once it is subscribed, so it misses nothing.
It never slows the control processes (their telemetry puts drop). If it dies the run goes on and
recording.rrd is rebuilt from the processes' traces (summary.json: "recording_source").

Crashes: the children run in their own process groups and get SIGTERM when this process dies
(PR_SET_PDEATHSIG). A dead operator or slave is reported within POLL_S, the others are stopped, and
the summary is assembled from what the processes checkpointed (`"partial": true`). A dead channel is
a link loss: reported as an event, the run goes on, and --restart-channel-after S restarts it (the
start message is republished every REPUBLISH_S, so the new channel rejoins the running session).

Exit codes: 0 done; 2 bad input, nothing started; 3 the router could not open; 4 a process failed or was not ready before the
start, or the orchestrator itself failed (one line on stderr); 5 the operator or the slave died (or the run
overran), partial summary; 6 the channel died and was not running again at the end, summary with the
events; 128 + N stopped by signal N (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP), partial summary."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import replace
from pathlib import Path
from typing import Any

import zenoh

from ..core.auth import ENV_KEY, NONCE_LEN, SampleAuth
from ..core.protocol import Keys
from ..core.scenario import Scenario, load
from ..runtime.frontdoor import OutDir, add_controller_args, scenario_for, seconds, warn
from ..runtime.node import playout_h_arg, publish_start, publish_stop
from ..runtime.procs import die_with_parent, stop_on_signals
from ..runtime.rt import add_rt_args, realtime_from_args
from ..runtime.session import SessionError, SessionOptions, open_session
from ..runtime.status import StatusReader

EXIT_NOT_READY = 4
EXIT_CRASHED = 5
EXIT_LINK_LOST = 6
EXIT_HELD = 7  # the slave held because the measured delay exceeded h (it exits 5 itself; --allow-hold)
SLAVE_EXIT_HELD = 5  # slave/robot.py EXIT_HELD
POLL_S = 0.1         # how often the children are polled: a crash is reported within this
REPUBLISH_S = 0.5    # the start message is republished this often, for late joiners
STOP_GRACE_S = 4.0   # after the stop message, before SIGTERM
KILL_GRACE_S = 3.0   # after SIGTERM, before SIGKILL of the process group
MAX_RESTARTS = 5


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _OldRerunConnect(argparse.Action):
    """`teleop run --connect URL`, the old spelling of --rerun-connect: --connect is a Zenoh endpoint
    everywhere else (operator, channel, slave, monitor, summarize), so one name means one thing."""

    def __call__(self, parser: argparse.ArgumentParser, ns: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        warn("run", [("--connect URL is the old name of --rerun-connect URL (the Rerun viewer); --connect "
                      "means a Zenoh endpoint everywhere else. It still works; use --rerun-connect")])
        setattr(ns, self.dest, values)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper-1", help="built-in name or TOML file")
    p.add_argument("--duration", type=seconds, default=None, help="seconds (default: the scenario's)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: a fresh out/run-<scenario>-<date>-<time>); one that holds "
                        "a run is refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace the results of a finished run in --out")
    p.add_argument("--allow-hold", action="store_true",
                   help=f"exit 0 even if the slave held because the measured delay exceeded h (else {EXIT_HELD})")
    p.add_argument("--force-csv", type=Path, default=None, metavar="FILE",
                   help="operator force CSV with columns t,F_h (s, N), as in `teleop sim`")
    p.add_argument("--restart-channel-after", type=seconds, default=None, metavar="S",
                   help="restart a channel that died S seconds later; it rejoins the running session "
                        "(default: a dead channel stays dead, the operator and slave hold)")
    p.add_argument("--name", default=None, help="session name (default: random)")
    p.add_argument("--channel-config", type=Path, default=None, help="impairments TOML ([ms], [sm])")
    p.add_argument("--seed", type=int, default=1)
    add_controller_args(p)
    p.add_argument("--playout-h", type=playout_h_arg, default=None, metavar="S|auto",
                   help="playout delay h at both ends (s), or auto (docs/adaptive-h.md)")
    p.add_argument("--no-channel", action="store_true", help="operator and slave talk directly")
    p.add_argument("--sample-key", type=Path, default=None, metavar="FILE",
                   help="seal with this key ring instead of a fresh per-run key (a provisioned deployment key)")
    p.add_argument("--insecure", action="store_true",
                   help="run unsealed (default: every sample and control message is sealed with a fresh "
                        "per-run key); the status line and summary.json say so")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--viewer", action="store_true", help="spawn the native Rerun viewer, live")
    g.add_argument("--serve-web", action="store_true", help="serve the browser viewer and print its URL")
    g.add_argument("--rerun-connect", dest="rerun_url", default=None, metavar="URL",
                   help="stream to a Rerun viewer that runs elsewhere (rerun+http://HOST:PORT/proxy; plain "
                        "gRPC, outside mutual TLS: an explicit opt-in, docs/rerun.md); unreachable: reported "
                        "within 2 s, the run goes on headless")
    g.add_argument("--connect", dest="rerun_url", action=_OldRerunConnect, default=None, metavar="URL",
                   help=argparse.SUPPRESS)
    p.add_argument("--bind", default="127.0.0.1",
                   help="address the web viewer and its gRPC server listen on (default 127.0.0.1; see "
                        "docs/rerun.md for viewing from another machine)")
    p.add_argument("--port", type=int, default=None, help="router port on 127.0.0.1 (default: a free one)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--links", choices=("auto", "router", "direct"), default="auto",
                   help="how the samples travel: through the router, or direct between the operator, channel "
                        "and slave (Zenoh peers on 127.0.0.1; the router still introduces them and serves "
                        "the monitor); auto: direct below Ts = 5 ms (docs/one-khz.md), else router")
    p.add_argument("--pin", choices=("auto", "none"), default="auto",
                   help="CPU affinity of the processes; auto: with --realtime below Ts = 5 ms, the operator and "
                        "the slave a core each, the channel a third if there is one (docs/one-khz.md, "
                        "\"Margin, pinning and priorities\"); none: the scheduler places every thread")
    add_rt_args(p, cpus=False)  # passed to operator, channel and slave; the orchestrator's embedded router too
    add_console_args(p)


CONSOLE_DEFAULT_S = 3600.0  # a console run without --duration lasts until stopped, at most this long


def add_console_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("console (a person drives the master from a browser; docs/console.md)")
    g.add_argument("--console", action="store_true",
                   help="serve the operator console: you drive the master with the mouse, a finger, the keys or a "
                        "gamepad and see the slave press on its environment; the run lasts until you press Stop "
                        f"or Ctrl-C (at most --duration, default {CONSOLE_DEFAULT_S:g} s); implies --allow-hold")
    g.add_argument("--console-port", type=int, default=8770, metavar="PORT", help="its port (default 8770; 0: any)")
    g.add_argument("--console-bind", default="127.0.0.1", metavar="ADDR",
                   help="its address (default 127.0.0.1; another needs --console-cert/--console-key and prints a "
                        "one-time token URL; or use an SSH tunnel, docs/console.md)")
    g.add_argument("--console-cert", type=Path, default=None, metavar="PEM", help="the page's TLS certificate")
    g.add_argument("--console-key", type=Path, default=None, metavar="PEM", help="... and its private key")


X_M_KEEP = 1000  # operator positions by step kept for the status line's error (Status.x_m)


class Status:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.last: dict[str, dict] = {}
        self.x_m: dict[int, float] = {}
        self.mode = ""  # "sealed" or "INSECURE", in front of the line
        self.reader = StatusReader(None, "")  # the run's (sealed: set_auth): what it refuses is counted
        self.take_errors = 0  # status messages that were read but could not be used

    def set_auth(self, auth: SampleAuth | None, session_name: str) -> None:
        """Sealed runs believe only sealed status from the operator and the slave (a forged `ready`
        must not start the run); the keyless channel's and monitor's stay plain."""
        self.reader = StatusReader(auth, session_name)

    def on_sample(self, sample: Any) -> None:
        """The Zenoh callback: it counts what it cannot read and never raises into Zenoh."""
        m = self.reader.read(sample)
        if m is None:
            return
        try:
            self._take(m)
        except Exception:  # noqa: BLE001 - status is informational
            with self.lock:
                self.take_errors += 1

    @property
    def unreadable(self) -> int:
        """Status messages not used: refused by the reader (by reason in refused()) or unusable."""
        return self.take_errors + sum(self.reader.counts().values())

    def refused(self) -> dict[str, int]:
        return self.reader.counts()

    def _take(self, m: dict) -> None:
        with self.lock:
            role = m.get("role", "?")
            if m.get("state") == "done":  # keep the last running numbers on the status line
                self.last.setdefault(role, {})["state"] = "done"
            else:
                self.last[role] = m
            if m.get("role") == "operator" and "x_m" in m:
                self.x_m[int(m["n"])] = float(m["x_m"])
                if len(self.x_m) > 2 * X_M_KEEP:  # bounded over runs of any length: the line needs the recent ones
                    for n in sorted(self.x_m)[:-X_M_KEEP]:
                        del self.x_m[n]

    def ready(self, roles: list[str]) -> bool:
        with self.lock:
            return all(self.last.get(r, {}).get("state") in ("ready", "running") for r in roles)

    def line(self, Ts: float) -> str:
        try:
            return self._line(Ts)
        except Exception:  # noqa: BLE001 - a forged status must not stop the run (status is unsealed)
            return f"{self.mode}  (status unreadable)"

    def _line(self, Ts: float) -> str:
        with self.lock:
            op, sl = self.last.get("operator", {}), self.last.get("slave", {})
            n = sl.get("n")
            err = ""
            if n is not None and n in self.x_m and "x_s" in sl:
                err = f"err {1e3 * (sl['x_s'] - self.x_m[n]):+7.1f} mm"
            d_ms = sl.get("delay")
            d_sm = op.get("delay")
            fmt = (lambda v: f"{1e3 * v:6.1f}" if isinstance(v, float) else "   -  ")
            sup = f"slave {sl.get('supervisor', '-'):10s} operator {op.get('supervisor', '-'):10s}"
            return (f"{self.mode + '  ' if self.mode else ''}t {0 if n is None else n * Ts:6.2f} s  {err:17s} {sup} delay m->s {fmt(d_ms)} ms "
                    f"s->m {fmt(d_sm)} ms  late/lost m->s {sl.get('late', 0)}/{sl.get('lost', 0)} "
                    f"s->m {op.get('late', 0)}/{op.get('lost', 0)}")


DIRECT_BELOW_TS = 0.005  # s: `--links auto` is direct from 200 Hz up


def resolve_links(links: str, Ts: float) -> str:
    """--links auto|router|direct -> router | direct.

    Through the router every sample costs the router process a read and a write per hop, twice
    (operator -> router -> channel -> router -> slave): at 1 kHz about 0.45 of a core, on a machine
    whose two cores the four control processes already need. Direct, the operator, channel and slave
    are Zenoh peers that the router introduces to each other (its gossip); the samples go
    peer to peer over loopback, and the router carries only the monitor's telemetry and the control
    messages. `teleop run` is one machine: the peers listen on 127.0.0.1 only, and the samples are
    still sealed. Deployments across machines keep the router path, where its ACL applies."""
    if links == "auto":
        return "direct" if Ts < DIRECT_BELOW_TS else "router"
    return links


def rt_priority_of(role: str, priority: int) -> int:
    """--rt-priority P: the control loops (operator, slave) get P; the channel and the embedded router
    P - 1 (at least 1). The network emulation and the router then yield a core to a control loop
    whose tick is due instead of making it wait until they block: at 1 kHz on 2 cores the loops'
    period error p99 went from 0.21-0.24 to 0.09-0.10 ms and the channel's forward error p99 from
    0.67 to 1.5 ms, within the scenarios' transport margin (docs/one-khz.md, "Margin, pinning and priorities")."""
    return priority if role in ("operator", "slave") else max(1, priority - 1)


def plan_cpus(pin: str, realtime: bool, Ts: float, allowed: set[int]) -> dict[str, list[int]]:
    """--pin auto|none -> the CPUs of each process that gets pinned (role -> CPUs; the others are free).

    auto pins only with --realtime below Ts = 5 ms and at least 2 CPUs: operator and slave a CPU
    each, the channel a third when there is one; the router and the (niced) monitor stay free, and
    the scheduler puts them where the pinned ones leave room. On 2 CPUs the channel stays free too:
    pinned next to the operator or the slave it overloaded that core (measured, docs/one-khz.md,
    "Margin, pinning and priorities")."""
    if pin == "none" or not realtime or Ts >= DIRECT_BELOW_TS or len(allowed) < 2:
        return {}
    c = sorted(allowed)
    plan = {"operator": [c[0]], "slave": [c[1]]}
    if len(c) >= 3:
        plan["channel"] = [c[2]]
    return plan


def _child_cmd(role: str, a: argparse.Namespace, endpoint: str, name: str, parts: Path, rid: str,
               rerun_url: str | None, instance: int = 1) -> list[str]:
    cmd = [sys.executable, "-m", "teleop.shared.cli", role, "--scenario", str(a.scenario), "--name", name,
           "--mode", "client", "--connect", endpoint]
    if role != "monitor" and getattr(a, "links_resolved", "router") == "direct":
        cmd[cmd.index("client")] = "peer"
        cmd += ["--listen", "tcp/127.0.0.1:0"]
    if a.duration is not None:
        cmd += ["--duration", str(a.duration)]
    for opt in ("controller", "motion"):  # every role: the monitor shows it, the halves must agree
        if getattr(a, opt, None) is not None:
            cmd += [f"--{opt}", getattr(a, opt)]
    cpus = getattr(a, "cpus_plan", {}).get(role)
    if cpus:
        cmd += ["--cpus", ",".join(map(str, cpus))]
    if role == "monitor":
        cmd += ["--save", str(parts / "monitor.rrd"), "--out", str(parts.parent), "--recording-id", rid]
        if rerun_url:
            cmd += ["--rerun-connect", rerun_url]
        if a.no_channel:
            cmd += ["--direct"]
        return cmd
    cmd += ["--out", str(parts)]
    if instance > 1:
        cmd += ["--instance", str(instance)]
    if a.playout_h is not None and role != "channel":
        cmd += ["--playout-h", str(a.playout_h)]
    if a.no_channel:
        cmd += ["--direct"]
    if getattr(a, "insecure", False) and role != "channel":
        cmd += ["--insecure"]  # else the key ring is in the environment (ENV_KEY), never on the command line
    if getattr(a, "realtime", False):
        cmd += ["--realtime", "--rt-priority", str(rt_priority_of(role, a.rt_priority)), "--rt-threads", a.rt_threads]
    if role == "slave" and getattr(a, "allow_hold", False):
        cmd += ["--allow-hold"]
    if role == "operator" and a.force_csv is not None:
        cmd += ["--force-csv", str(a.force_csv)]
    if role == "operator" and getattr(a, "console", False):
        cmd += ["--console", "--console-port", str(a.console_port), "--console-bind", a.console_bind]
        if a.console_cert is not None and a.console_key is not None:
            cmd += ["--console-cert", str(a.console_cert), "--console-key", str(a.console_key)]
        if getattr(a, "viewer_web_url", None):
            cmd += ["--viewer-url", a.viewer_web_url]
        if a.channel_config is not None:
            cmd += ["--channel-config", str(a.channel_config)]
    if role == "channel":
        cmd += ["--seed", str(a.seed)]
        if a.channel_config is not None:
            cmd += ["--channel-config", str(a.channel_config)]
    return cmd


def check_inputs(a: argparse.Namespace) -> tuple[Scenario, list[str]]:
    """Every front-door check, before anything starts: one-line ValueErrors (exit 2), and warnings."""
    from ..core.impairments import load_channel_config

    if getattr(a, "console", False):
        from ...operator.console import is_loopback

        if a.force_csv is not None:
            raise ValueError("--console and --force-csv exclude each other: the person's hand is the force")
        if not is_loopback(a.console_bind) and (a.console_cert is None or a.console_key is None):
            raise ValueError(f"--console-bind {a.console_bind}: a console reachable from other machines needs TLS "
                             "(--console-cert and --console-key); or keep 127.0.0.1 and use an SSH tunnel "
                             "(docs/console.md)")
        if a.duration is None:
            a.duration = CONSOLE_DEFAULT_S
        a.allow_hold = True  # a person raising the delay past h makes the slave hold: that is the lesson
        if getattr(a, "controller", None) is None and load(a.scenario).controller == "dgpc":
            # a person is faster than the paper's profile: the DGPC that plans within the actuator's limits
            # (docs/dgpc-qp.md; docs/console.md has the offline numbers behind this choice)
            a.controller = "dgpc-qp"
    scen, notes = scenario_for(a.scenario, a.duration, a.force_csv, getattr(a, "controller", None),
                               getattr(a, "motion", None))
    if a.playout_h == "auto":  # as every role does with it (node.Node): [playout] h = "auto"
        scen = replace(scen, playout=replace(scen.playout, h="auto"))
        scen.validate()
    if scen.playout.auto and (a.no_channel or a.channel_config is None):
        raise ValueError('[playout] h = "auto" needs the channel and --channel-config (a path whose delay can change)')
    if a.no_channel and (a.channel_config is not None or a.restart_channel_after is not None):
        raise ValueError("--channel-config and --restart-channel-after need the channel; drop --no-channel")
    if not a.no_channel:
        load_channel_config(a.channel_config, *scen.channel_delays)
    if a.sample_key is not None:
        if getattr(a, "insecure", False):
            raise ValueError("--insecure and --sample-key exclude each other: drop one")
        SampleAuth.from_file(a.sample_key)
    if a.viewer and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError("--viewer needs a display (DISPLAY is not set): use --serve-web, "
                         "--connect URL, or open the saved recording.rrd with `rerun` later")
    if a.rerun_url and not a.rerun_url.startswith(("rerun+http://", "rerun+https://", "rerun://")):
        raise ValueError(f"--rerun-connect {a.rerun_url!r}: a Rerun gRPC URL looks like rerun+http://HOST:9876/proxy")
    return scen, notes


def run(a: argparse.Namespace) -> int:
    scen, notes = check_inputs(a)
    a.links_resolved = resolve_links(a.links, scen.Ts)
    a.cpus_plan = plan_cpus(getattr(a, "pin", "auto"), getattr(a, "realtime", False), scen.Ts,
                            set(os.sched_getaffinity(0)))
    warn("run", notes)
    try:
        out = OutDir.claim(a.out, scen.name, overwrite=a.overwrite)
    except OSError as e:  # e.g. an --out this user may not create
        return _fail(f"cannot use the output folder: {e}", 2)
    if a.out is None:
        print(f"teleop run: writing to {out.path}", file=sys.stderr)
    try:
        return _Run(a, scen, out.path).main()
    except SessionError as e:  # the embedded router: e.g. --port in use
        return _fail(str(e), 3)
    except (RuntimeError, OSError, zenoh.ZError) as e:  # the orchestrator's own failure; main() stopped the children
        return _fail(f"{type(e).__name__}: {e}", EXIT_NOT_READY)
    finally:
        out.close()


def _fail(msg: str, code: int) -> int:
    """One line on stderr, no traceback; returns the exit code."""
    print(f"teleop run: {' '.join(msg.split())}", file=sys.stderr)
    return code


class Interrupted(Exception):
    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Signals:
    """SIGINT, SIGTERM and SIGHUP all stop the run cleanly (Interrupted, raised in the main thread at its
    next check(), every POLL_S); held back while children are spawned or stopped, so none is left half
    started or unstopped. The signals arrive through procs.stop_on_signals (a thread reads them from the
    wakeup fd; the Python-level handler does nothing), never a handler that raises or sets an Event
    itself: a burst of them (PR_SET_PDEATHSIG sends one per exiting thread of a dead parent) cannot
    interrupt the stop or leave a lock half taken."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self) -> None:
        self.deferred = True
        self.pending: int | None = None
        self.raised = False
        self.old = {s: signal.getsignal(s) for s in self.SIGNALS}
        stop_on_signals(self._on_stop, self.SIGNALS)

    def _on_stop(self, names: list[str]) -> None:  # the signal thread
        if self.pending is None:
            self.pending = int(signal.Signals[names[0]])

    def check(self) -> None:
        """Raise Interrupted once, for the first stop signal, unless held."""
        if not self.deferred and not self.raised and self.pending is not None:
            self.deferred = self.raised = True  # a second signal (SIGHUP after SIGTERM) must not interrupt the stop
            raise Interrupted(self.pending)

    def allow(self) -> None:
        self.deferred = False
        self.check()

    def hold(self) -> None:
        self.deferred = True

    def restore(self) -> None:
        """The handlers from before (after the run: Ctrl-C during the summary interrupts it as usual)."""
        signal.set_wakeup_fd(-1)
        for s, h in self.old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def _exit_text(rc: int) -> str:
    if rc < 0:
        with contextlib.suppress(ValueError):
            return f"exit {rc}, {signal.Signals(-rc).name}"
    return f"exit {rc}"


class _Child:
    def __init__(self, role: str, instance: int, popen: subprocess.Popen, log: Path):
        self.role, self.instance, self.p, self.log = role, instance, popen, log
        self.rc: int | None = None

    @property
    def name(self) -> str:
        return self.role if self.instance == 1 else f"{self.role}-{self.instance}"

    def running(self) -> bool:
        return self.rc is None

    def tail(self, n: int = 3) -> str:
        try:
            lines = [ln.strip() for ln in self.log.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            lines = []
        return " | ".join(lines[-n:]) if lines else "(log empty)"


class _Run:
    """One `teleop run`: start, supervise, stop, summarise."""

    def __init__(self, a: argparse.Namespace, scen: Scenario, out: Path):
        self.a, self.scen, self.out = a, scen, out
        self.parts = out / "parts"
        self.name = a.name or f"run{uuid.uuid4().hex[:8]}"
        self.rid = f"teleop-{self.name}"
        self.keys = Keys(self.name)
        self.status = Status()
        self.children: list[_Child] = []
        self.events: list[dict] = []
        self.epoch: float | None = None
        self.interrupted: int | None = None
        self.crashed: _Child | None = None
        self.overran = False
        self.not_ready = False
        self.restarts = 0
        self.restart_at: float | None = None
        self.channel_down = False
        self.held = False
        self.t_wall0 = time.time()
        self.preexec = die_with_parent()
        # sealed by default: a fresh key ring per run (or the provisioned one), handed over in the
        # environment; the nonce goes into the (sealed) start and is bound into every tag
        self.auth = (None if getattr(a, "insecure", False)
                     else SampleAuth.from_file(a.sample_key) if a.sample_key is not None else SampleAuth.generate())
        self.nonce = secrets.token_bytes(NONCE_LEN)
        # the operator's playout delay, which the slave needs for F_e as felt at the master (in the start)
        self.d_sm = round(a.playout_h / scen.Ts) if a.playout_h not in (None, "auto") else scen.playout_d("sm")
        self.status.mode = "sealed" if self.auth is not None else "INSECURE"
        self.status.set_auth(self.auth, self.name)

    def run_info(self) -> dict:
        """What a monitor, a recorder or a test needs to attach (never the key)."""
        return {"session_name": self.name, "router_endpoint": self.endpoint,
                "links": getattr(self.a, "links_resolved", "router"), "cpus": getattr(self.a, "cpus_plan", {}),
                "sealed": self.auth is not None,
                "insecure": self.auth is None, "key_id": self.auth.key_id.hex() if self.auth is not None else None}

    # ---- helpers ----------------------------------------------------------------------------------
    def _t(self) -> float | None:
        return None if self.epoch is None else round(time.time() - self.epoch, 3)

    def event(self, kind: str, detail: str) -> None:
        self.events.append({"t_s": self._t(), "n": None, "role": "orchestrator", "kind": kind, "detail": detail})

    def say(self, msg: str) -> None:
        """One line on stderr, on a line of its own below the status line."""
        print(("\n" if sys.stderr.isatty() and not self.a.quiet else "") + f"teleop run: {msg}",
              file=sys.stderr, flush=True)

    def _spawn(self, role: str, instance: int = 1) -> _Child:
        stem = role if instance == 1 else f"{role}-{instance}"
        log_path = self.parts / f"{stem}.log"
        cmd = _child_cmd(role, self.a, self.endpoint, self.name, self.parts, self.rid, self.rerun_url, instance)
        with open(log_path, "w") as log:  # the child has its own descriptor
            p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=self.env,
                                 start_new_session=True,
                                 preexec_fn=self.preexec)  # noqa: PLW1509 - only prctl, looked up before the fork
        child = _Child(role, instance, p, log_path)
        self.children.append(child)
        return child

    # ---- the monitor and the viewer ----------------------------------------------------------------
    def _viewer_sink(self) -> str | None:
        """The viewer's gRPC URL for the monitor: a child viewer (--viewer, --serve-web), or --connect
        when it answers (else reported now, within PROBE_S, and the run goes on headless)."""
        from ..views.viewers import probe_url, start_viewer

        a = self.a
        if a.rerun_url:
            why = probe_url(a.rerun_url, 2.0)
            if why is None:
                return a.rerun_url
            self.say(f"cannot reach --rerun-connect {a.rerun_url}: {why}; the run goes on headless and still writes "
                     f"{self.out}/recording.rrd")
            self.event("viewer_unreachable", f"{a.rerun_url}: {why}")
            return None
        if not (a.viewer or a.serve_web):
            return None
        try:
            self.viewer = start_viewer("web" if a.serve_web else "native", self.out / "viewer.log", bind=a.bind,
                                       detach=a.viewer, preexec=None if a.viewer else self.preexec)
        except RuntimeError as e:
            self.say(f"{e}; the run goes on headless")
            return None
        if self.viewer.web_url:
            print(f"rerun web viewer: {self.viewer.web_url}", file=sys.stderr, flush=True)
            if a.bind in ("0.0.0.0", "::"):
                self.say(f"the web viewer listens on every interface ({a.bind}), without authentication")
        self.say(f"the viewer's own log: {self.viewer.log}")
        return self.viewer.grpc_url

    def _start_monitor(self) -> None:
        log_path = self.parts / "monitor.log"
        cmd = _child_cmd("monitor", self.a, self.endpoint, self.name, self.parts, self.rid, self.rerun_url)
        with open(log_path, "w") as log:
            env = {k: v for k, v in self.env.items() if k != ENV_KEY}  # a viewer holds no key (keyless decoding)
            p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                 preexec_fn=self.preexec)  # noqa: PLW1509 - only prctl, looked up before the fork
        self.monitor = _Child("monitor", 1, p, log_path)

    def _monitor_up(self) -> bool:
        m = self.monitor
        if m is None or m.rc is not None:
            return False
        if (rc := m.p.poll()) is not None:
            m.rc = rc
            self.event("monitor_exited", f"monitor exited ({_exit_text(rc)}): recording.rrd from the traces")
            self.say(f"the monitor exited ({_exit_text(rc)}); the run goes on, recording.rrd will be rebuilt "
                     f"from the processes' traces; last log lines: {m.tail()}")
            return False
        return True

    def _stop_monitor(self) -> None:
        """It ends by itself once every role sent its last telemetry; else SIGTERM (it then writes what
        it has), then SIGKILL."""
        m = self.monitor
        if m is None:
            return
        for grace, sig in ((15.0, signal.SIGTERM), (10.0, signal.SIGKILL)):
            t_end = time.time() + grace
            while time.time() < t_end and m.p.poll() is None:
                time.sleep(0.05)
            if m.p.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(m.p.pid, sig)
        m.rc = m.p.wait()

    def _poll(self) -> list[_Child]:
        exited = []
        for c in self.children:
            if c.rc is None and (rc := c.p.poll()) is not None:
                c.rc = rc
                exited.append(c)
        return exited

    def _peers_running(self) -> bool:
        return any(c.running() for c in self.children if c.role != "channel")

    # ---- the run ----------------------------------------------------------------------------------
    def main(self) -> int:
        self.parts.mkdir(parents=True, exist_ok=True)
        port = self.a.port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.roles = ["slave", "operator"] + ([] if self.a.no_channel else ["channel"])
        self.env = self._child_env()
        self.viewer = None
        self.monitor: _Child | None = None
        self.rerun_url = self._viewer_sink()
        self._plan_console()
        info = self.run_info()
        (self.out / "attach.json").write_text(json.dumps(info, indent=2) + "\n")
        print(f"teleop run: session {self.name} on router {self.endpoint}, "
              + (f"sealed (key id {info['key_id']})" if info["sealed"] else "UNSEALED (--insecure)")
              + ("; samples direct between the processes (--links)" if info["links"] == "direct" else "")
              + f"; attach: {self.out / 'attach.json'}", file=sys.stderr, flush=True)
        self.sig = sig = _Signals()
        self.realtime: dict = {"requested": False}
        try:
            with open_session(SessionOptions(mode="router", listen=[self.endpoint]), "router") as router:
                self.router = router
                sub = router.declare_subscriber(f"{self.keys.prefix}/status/*", self.status.on_sample)
                try:
                    self._start_monitor()
                    # --realtime: the embedded router routes every sample twice per hop and competes with
                    # the loops; asked only now, so the (niced) monitor and viewer do not inherit SCHED_FIFO
                    self.realtime = realtime_from_args(
                        argparse.Namespace(**{**vars(self.a), "rt_priority": rt_priority_of("router", self.a.rt_priority)}),
                        "run (router)")
                    for role in self.roles:
                        self._spawn(role)
                    sig.allow()
                    if self._wait_ready():
                        self.epoch = publish_start(router, self.keys, self.scen.steps, leader="orchestrator",
                                                   nonce=self.nonce, auth=self.auth, d_sm=self.d_sm,
                                                   netctl=self.netctl)
                        self._supervise()
                    sig.hold()
                except Interrupted as e:
                    sig.hold()
                    self.interrupted = e.signum
                    self.event("interrupted", f"{e}: stopping the processes")
                    self.say(f"interrupted ({e}): stopping the processes")
                finally:
                    sig.hold()
                    self._stop_all()
                    self._stop_monitor()
                    sub.undeclare()
        finally:
            sig.restore()
        if not self.a.quiet:
            _status(self.status.line(self.scen.Ts))
            if sys.stderr.isatty():
                print(file=sys.stderr)
        return self._finish()

    def _child_env(self) -> dict[str, str]:
        # One BLAS thread per process: the loops' products are small, and on a loaded 2-core machine an
        # OpenBLAS thread pool once made a 252 x 1500 product take 8 ms instead of 0.3 ms (docs/one-khz.md).
        blas = {k: os.environ.get(k, "1") for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
        env = dict(os.environ, PYTHONUNBUFFERED="1", **blas)
        env.pop(ENV_KEY, None)
        if self.auth is not None:
            env[ENV_KEY] = self.auth.to_env()
        return env

    def _plan_console(self) -> None:
        """--console: the page links the web viewer; the leader lets the console's operator change the
        network live (docs/console.md)."""
        self.a.viewer_web_url = self.viewer.web_url if self.viewer is not None else None
        self.netctl = "operator" if getattr(self.a, "console", False) and not self.a.no_channel else None
        self.person_stopped = False
        self.console_url: str | None = None

    def _announce_console(self) -> None:
        """Print the console's URL once the operator has written it (parts/console.json)."""
        if self.console_url is not None or not getattr(self.a, "console", False):
            return
        with contextlib.suppress(OSError, ValueError, KeyError):
            self.console_url = json.loads((self.parts / "console.json").read_text())["url"]
            print(f"teleop run: console at {self.console_url} (Stop on the page or Ctrl-C ends the run)",
                  file=sys.stderr, flush=True)

    def _wait_ready(self) -> bool:
        deadline = time.time() + 60
        while not self.status.ready(self.roles + (["monitor"] if self._monitor_up() else [])):
            self._announce_console()
            for c in self._poll():
                self.say(f"{c.name} exited before the start ({_exit_text(c.rc)}); last log lines: {c.tail(5)}")
                self.not_ready = True
                return False
            if time.time() > deadline:
                self.say(f"the processes did not become ready within 60 s; see {self.parts}")
                self.not_ready = True
                return False
            time.sleep(POLL_S)
            self.sig.check()
        return True

    def _supervise(self) -> None:
        assert self.epoch is not None
        end = self.epoch + self.scen.duration + 60
        next_pub = time.time() + REPUBLISH_S
        next_line = 0.0
        while True:
            now = time.time()
            if now >= next_pub:  # late joiners (a restarted channel) take the same start
                publish_start(self.router, self.keys, self.scen.steps, leader="orchestrator", epoch=self.epoch,
                              nonce=self.nonce, auth=self.auth, d_sm=self.d_sm, netctl=self.netctl)
                next_pub = now + REPUBLISH_S
            for c in self._poll():
                self._exited(c)
            if self.crashed is not None or self.person_stopped:
                return
            self._announce_console()
            if self.restart_at is not None and now >= self.restart_at:
                self.restart_at = None
                if self._peers_running():
                    self.restarts += 1
                    self.sig.hold()  # no child half started
                    try:
                        c = self._spawn("channel", instance=1 + self.restarts)
                    finally:
                        self.sig.allow()
                    self.event("child_restarted", f"channel instance {c.instance} (pid {c.p.pid})")
                    self.say(f"channel restarted (instance {c.instance}); it rejoins the running session")
                    self.channel_down = False
            if not any(c.running() for c in self.children) and self.restart_at is None:
                return
            if now > end:
                self.overran = True
                self.event("overran", "the run did not finish within its duration + 60 s")
                self.say("the run did not finish within its duration + 60 s: stopping it")
                return
            if self.monitor is not None and self.monitor.rc is None:
                self._monitor_up()  # a dead monitor is reported, the run goes on
            if not self.a.quiet and now >= next_line:
                _status(self.status.line(self.scen.Ts))
                next_line = now + 0.25
            time.sleep(POLL_S)
            self.sig.check()

    def _exited(self, c: _Child) -> None:
        assert c.rc is not None
        if c.role == "operator" and c.rc == 0 and getattr(self.a, "console", False):
            self.person_stopped = True  # the console's Stop: the run ends here, for every process
            self.event("console_stop", "the person stopped the run from the console")
            self.say("stopped from the console")
            return
        if c.role == "slave" and c.rc == SLAVE_EXIT_HELD:
            self.held = True
            self.event("slave_held", "the slave held because the measured delay exceeded h (see its events)")
            self.say("the slave held: the measured delay exceeded h; raise --playout-h or pass --allow-hold")
            return
        if c.role != "channel":
            if c.rc != 0:
                self.crashed = c
                self.event("child_exited", f"{c.name} died ({_exit_text(c.rc)})")
                self.say(f"{c.name} died ({_exit_text(c.rc)}) at t = {self._t()} s; stopping the others; "
                         f"last log lines: {c.tail()}")
            return
        if self._peers_running():
            self.channel_down = True
            self.event("channel_lost", f"{c.name} died ({_exit_text(c.rc)}): link lost")
            again = self.a.restart_channel_after
            if again is not None and self.restarts < MAX_RESTARTS:
                self.restart_at = time.time() + again
                plan = f"restarting it in {again:g} s"
            else:
                plan = "the run goes on without it (--restart-channel-after S restarts it)"
            self.say(f"{c.name} died ({_exit_text(c.rc)}) at t = {self._t()} s: link lost, operator and slave "
                     f"go on; {plan}; last log lines: {c.tail()}")
        elif c.rc != 0:
            self.event("child_exited", f"{c.name} exited ({_exit_text(c.rc)}) after the run")

    def _stop_all(self) -> None:
        """Stop message on ctl, then SIGTERM to each process group, then SIGKILL: no orphans."""
        self.restart_at = None
        if not any(c.p.poll() is None for c in self.children):
            self._poll()
            return
        with contextlib.suppress(Exception):
            publish_stop(self.router, self.keys, "orchestrator", self.nonce, self.auth)
        if self.auth is not None:  # the keyless channel cannot verify a sealed stop: it gets SIGTERM
            for c in self.children:
                if c.role == "channel" and c.p.poll() is None:
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(c.p.pid, signal.SIGTERM)
        for grace, sig in ((STOP_GRACE_S, signal.SIGTERM), (KILL_GRACE_S, signal.SIGKILL)):
            t_end = time.time() + grace
            while time.time() < t_end and any(c.p.poll() is None for c in self.children):
                time.sleep(0.05)
            for c in self.children:
                if c.p.poll() is None:
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(c.p.pid, sig)
        for c in self.children:
            c.p.wait()
        self._poll()

    # ---- results ----------------------------------------------------------------------------------
    def _code(self) -> int:
        if self.interrupted == signal.SIGINT and getattr(self.a, "console", False):
            return 0  # Ctrl-C is how a person ends a console run
        if self.interrupted is not None:
            return 128 + self.interrupted
        if self.not_ready:
            return EXIT_NOT_READY
        if self.crashed is not None or self.overran:
            return EXIT_CRASHED
        if self.channel_down:
            return EXIT_LINK_LOST
        if self.held:
            return EXIT_HELD
        return 0

    def _finish(self) -> int:
        code = self._code()
        kids = self.children + ([self.monitor] if self.monitor is not None else [])
        doc = {"role": "orchestrator", "name": self.name, "epoch": self.epoch, "exit_code": code, **self.run_info(),
               "children": [{"name": c.name, "pid": c.p.pid, "rc": c.rc} for c in kids],
               "viewer": None if self.viewer is None else {"pid": self.viewer.proc.pid, "grpc_url": self.viewer.grpc_url,
                                                            "web_url": self.viewer.web_url},
               "events": self.events, "realtime": getattr(self, "realtime", None),
               "status_unreadable": self.status.unreadable,
               "status_refused": self.status.refused()}
        (self.parts / "orchestrator.json").write_text(json.dumps(doc, indent=2) + "\n")
        from .summary import assemble, print_table

        if self.epoch is None or not any((self.parts / f"{r}.json").exists() for r in ("operator", "slave")):
            self.say("stopped before the run started: no summary")
            if self.viewer is not None and not self.a.viewer:
                self.viewer.stop()
            return code
        summary = assemble(self.out, self.scen, self.rid, channel=not self.a.no_channel,
                           wall_s=time.time() - self.t_wall0, run_info=self.run_info())
        print_table(summary)
        print(f"wrote {self.out}/summary.json, {self.out}/figure.png, {self.out}/recording.rrd"
              + (" (partial)" if summary.get("partial") else ""))
        if self.viewer is not None and self.a.serve_web:
            if code == 0:
                print(f"the web viewer keeps serving this run at {self.viewer.web_url}; Ctrl-C to stop",
                      file=sys.stderr, flush=True)
                served = threading.Event()  # until SIGINT, SIGTERM or SIGHUP (procs.stop_on_signals)
                stop_on_signals(lambda _names: served.set())
                served.wait()
            self.viewer.stop()
        return code


def _status(line: str) -> None:
    if sys.stderr.isatty():
        print("\r" + line, end="", file=sys.stderr, flush=True)


__all__ = ["EXIT_CRASHED", "EXIT_HELD", "EXIT_LINK_LOST", "EXIT_NOT_READY", "add_arguments", "check_inputs", "free_port",
           "run"]
