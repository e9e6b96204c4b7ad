"""`teleop monitor`: the one process that imports Rerun (the dora-rerun pattern: control nodes
publish, one node visualises).

It subscribes, by exact key (access control does not deliver wildcards reliably), to the session's
samples (ms/tx, sm/tx and, with a channel, ms/rx, sm/rx), to each role's telemetry
(`teleop/<name>/telemetry/<role>`, shared/runtime/telemetry.py) and to the status messages, and logs it all
into one Rerun recording: the same traces the processes used to log, the live tracking error
(x_s(k) - x_m(k) matched by step index, the prediction error and the RMS so far), a spatial scene,
the scenario, the events and the final metrics. Sinks: ``--save FILE.rrd``, ``--viewer`` (native,
a child process), ``--serve-web`` (`rerun --serve-web` as a child, bound to ``--bind``, default
127.0.0.1), ``--rerun-connect URL`` (a viewer elsewhere: probed first; unreachable means a one-line
report within PROBE_S and the monitor goes on with the other sinks). It runs niced (``--nice``),
so the control loops win the CPU; nothing it does can slow them (their telemetry puts drop).

Zenoh callbacks only append to a bounded queue; one thread drains it every CYCLE_S and logs. The
monitor ends when every expected role has sent its last telemetry (done), or on SIGINT/SIGTERM;
either way it logs the final metrics and closes the file. docs/rerun.md describes the recording.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from ..core.protocol import Decoder, Keys, MasterSample, SlaveSample
from ..runtime.frontdoor import add_controller_args, seconds
from ..runtime.procs import stop_on_signals
from ..runtime.session import SessionError, SessionOptions, open_session
from ..runtime.telemetry import FIELDS, TelemetryError, telemetry_key, unpack
from .monitor_core import (
    SceneScale,
    TrackingMatcher,
    Workspace,
    metrics_markdown,
    scenario_markdown,
    scene_items,
)

CYCLE_S = 0.1      # how often the queue is drained
SEND_EVERY = 10    # cycles per send (1 s): fewer, larger chunks (a software-rendered web viewer ingests per chunk)
PROBE_S = 2.0      # TCP probe of --rerun-connect: the report comes within this
QUEUE_MAX = 200_000  # messages; beyond, the oldest are dropped (counted)
SCENE_EVERY_S = 0.1  # the scene at most at 10 Hz of step time
# Long runs (docs/rerun.md, "Long runs"): the Rerun SDK keeps memory in proportion to the chunks a
# RecordingStream has sent (rerun-sdk 0.41, rerun issue 12623; measured ~6 MB per minute of paper-1 at
# full rate, and closing the stream for a new one freed neither it nor its threads). So the first FULL_S
# of step time is recorded at full rate, then every scalar and the scene at most at LONG_HZ, gathered
# and sent every LONG_SEND cycles of SEND_EVERY (one chunk per entity per LONG_SEND s); the full-rate
# traces are in the results (operator.npz, slave.npz) whatever the run's length.
FULL_S = 60.0
LONG_HZ = 2.0
LONG_SEND = 30  # handles (30 s) per send after FULL_S
XS_MAX = 200_000  # slave positions kept for the end-of-run check against teleop sim (_vs_sim's limit)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--name", default="default", help="session name (teleop/<name>/...)")
    p.add_argument("--scenario", default="paper-1", help="the run's scenario (text panel, scales, Ts)")
    add_controller_args(p)  # the run's controller and operator model (the text panel, the reference sim)
    p.add_argument("--duration", type=seconds, default=None)
    p.add_argument("--save", type=Path, default=None, metavar="FILE.rrd", help="write the recording to this file")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for the viewer's own log (viewer.log; default: the --save folder, else .)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--viewer", action="store_true", help="start the native Rerun viewer (needs a display)")
    g.add_argument("--serve-web", action="store_true", help="serve the web viewer and print its URL")
    g.add_argument("--rerun-connect", default=None, metavar="URL",
                   help="stream to a Rerun viewer or server elsewhere (rerun+http://HOST:PORT/proxy)")
    p.add_argument("--bind", default="127.0.0.1",
                   help="address the web viewer and its gRPC server listen on (default 127.0.0.1; "
                        "0.0.0.0 exposes an unauthenticated viewer to the network)")
    p.add_argument("--grpc-port", type=int, default=None, help="--serve-web/--viewer gRPC port (default: free)")
    p.add_argument("--web-port", type=int, default=None, help="--serve-web HTTP port (default: free)")
    p.add_argument("--recording-id", default=None, help="default teleop-<name>")
    p.add_argument("--direct", action="store_true", help="no channel: no rx keys, no channel telemetry")
    p.add_argument("--window", type=float, default=None, metavar="S",
                   help="show only the last S seconds before the time cursor (default: the whole run)")
    p.add_argument("--nice", type=int, default=10, help="niceness of the monitor and its viewer (default 10)")
    p.add_argument("--keep-serving", action="store_true",
                   help="with --serve-web: keep serving after the run until Ctrl-C")
    p.add_argument("--max-s", type=seconds, default=None,
                   help="give up this long after the start if the roles never end (default: duration + 120 s)")
    p.add_argument("--full-s", type=seconds, default=FULL_S,
                   help=f"record the first S seconds of step time at full rate, then at most {LONG_HZ:g} Hz, sent "
                        f"every {LONG_SEND} s (default {FULL_S:g}; 0: always full rate; the monitor's memory "
                        "grows ~6 MB a minute at full rate with paper-1; the results keep the full-rate traces)")
    SessionOptions.add_arguments(p)


class _Inbox:
    """Zenoh callbacks append (kind, payload, arrival time); the drain thread takes them all."""

    def __init__(self) -> None:
        self.q: deque[tuple[str, bytes, float]] = deque()
        self.lock = threading.Lock()
        self.dropped = 0

    def cb(self, kind: str) -> Any:
        def on(sample: Any) -> None:
            item = (kind, sample.payload.to_bytes(), time.time())
            with self.lock:
                if len(self.q) >= QUEUE_MAX:
                    self.q.popleft()  # drop-oldest: a lagging monitor loses history, never blocks
                    self.dropped += 1
                self.q.append(item)
        return on

    def take(self) -> list[tuple[str, bytes, float]]:
        with self.lock:
            items, self.q = list(self.q), deque()
        return items


def reads_samples(Ts: float) -> bool:
    """Whether the monitor subscribes to the sample streams themselves at period Ts.

    Every such subscription makes the router send a second copy of every sample, and the monitor
    decode it: at 1 kHz that was about 4000 messages/s more for the router (which shares the CPU
    with the control loops) and 0.2-0.3 of a core for the monitor. From SAMPLES_MIN_TS down, the
    tracking error is paired from the telemetry rows instead (the same floats: a row of step k holds
    x_m(k) and x_s(k), the states the samples of step k carry), and /network/*/channel_transit, the
    monitor's own view of the transit, is not drawn (the receivers' measured delays still are)."""
    return Ts >= SAMPLES_MIN_TS


SAMPLES_MIN_TS = 0.005  # s: 200 Hz and slower


class Monitor:
    """The logging side: everything in here runs on the drain thread."""

    def __init__(self, rec: Any, scen: Any, roles: tuple[str, ...], window_s: float | None,
                 full_s: float = FULL_S):
        from . import rerun_log as rl

        self.rl, self.rec, self.scen, self.roles = rl, rec, scen, roles
        self.Ts = scen.Ts
        self.samples = reads_samples(self.Ts)
        self.window_s = window_s
        # pairs wait at most 2 minutes of steps (at 20 Hz 2400, not 20,000: bounded memory within minutes)
        self.match = TrackingMatcher(window=min(TrackingMatcher.window, max(1000, round(120.0 / self.Ts))))
        self.decoders = {f"{x}:{d}": Decoder() for x in ("tx", "rx") for d in ("ms", "sm")}  # sealed: read unchecked
        self.tel_rejected: dict[str, int] = {}
        self.last_seq: dict[str, int] = {}
        self.gaps: dict[str, int] = dict.fromkeys(roles, 0)
        self.done: set[str] = set()
        self.final: dict[str, dict] = {}
        self.rows: dict[str, dict[int, dict[str, float | None]]] = {"operator": {}, "slave": {}}
        self.last: dict[str, dict[str, float | None]] = {r: {} for r in roles}
        self.tx_t: dict[str, dict[int, float]] = {"ms": {}, "sm": {}}
        # the slave's trace for the end-of-run check against teleop sim: a fixed array (bounded, 8 B a step)
        self.x_s = np.full(max(scen.steps, 1) if scen.steps <= XS_MAX else 0, np.nan)  # longer: no check
        self.moved: set[str] = set()
        self.full_k = round(full_s / self.Ts) if full_s > 0 else None  # from this step on: LONG_HZ
        self.long_every = max(1, round(1.0 / (LONG_HZ * self.Ts)))
        self._cols: Any = None  # the columns gathered since the last send (and _scene_cols)
        self._scene_cols: Any = None
        self._handles = 0
        self.scene_every = max(1, round(SCENE_EVERY_S / self.Ts))
        self.scene_next = 0
        self.counts = {"telemetry": 0, "samples": 0, "events": 0, "scalars": 0}
        F = scen.force(np.arange(scen.steps) * self.Ts)
        self.F_ref = max(float(abs(F).max()) if len(F) else 1.0, 1e-6)
        self.scale = SceneScale.for_forces(self.F_ref)
        self.workspace = scenario_workspace(scen)
        self._statics()
        self._metrics(final=False, k=0)

    def _statics(self) -> None:
        """What the recording starts with: styles, the rails, the scenario, the blueprint."""
        rl, rec = self.rl, self.rec
        rl.log_styles(rec, rl.ENTITIES)
        rl.log_scene_static(rec, self.workspace.rail)
        rec.log("/scenario", rl.rr.TextDocument(scenario_markdown(self.scen), media_type="text/markdown"), static=True)
        self._blueprint()


    # ---- output ---------------------------------------------------------------------------------
    def _blueprint(self) -> None:
        ws = self.workspace
        self.rec.send_blueprint(self.rl.blueprint(self.window_s, counters=self.moved,
                                                  ranges={"scene_x": ws.x, "scene_y": ws.y}))

    def _metrics(self, final: bool, k: int) -> None:
        m: dict[str, Any] = {"steps": self.match.n, "rms_error_m": self.match.rms, "max_error_m": self.match.max_abs,
                             "rms_prediction_error_m": self.match.rms_pred,
                             "telemetry_gaps": sum(self.gaps.values())}
        sl, op = self.last.get("slave", {}), self.last.get("operator", {})
        m.update({"ms_late": sl.get("ms_late"), "ms_lost": sl.get("ms_lost"), "sm_late": op.get("sm_late"),
                  "sm_lost": op.get("sm_lost"), "operator_missed": op.get("missed"), "slave_missed": sl.get("missed")})
        for r in ("operator", "slave"):
            t = (self.final.get(r) or {}).get("timing") or {}
            pe = t.get("period_error_ms") if isinstance(t, dict) else None
            m[f"{r}_p99_ms"] = pe.get("p99") if isinstance(pe, dict) else None
        if final:
            m["max_abs_diff_vs_sim_m"] = self.diff_vs_sim
        self.metrics = m
        self.rec.set_time(self.rl.STEP, sequence=k)
        self.rec.set_time(self.rl.SIM_TIME, duration=k * self.Ts)
        self.rec.log("/metrics", self.rl.rr.TextDocument(metrics_markdown(m, final), media_type="text/markdown"))

    diff_vs_sim: float | None = None

    # ---- input ----------------------------------------------------------------------------------
    def handle(self, items: list[tuple[str, bytes, float]], flush: bool = False) -> None:
        """Log what arrived. In the long part of a run (after full_s) the columns are gathered over
        LONG_SEND handles and sent then (or with flush): Rerun's cost is per chunk, not per value."""
        if self._cols is None:
            self._cols, self._scene_cols = self.rl.Columns(), self.rl.SceneColumns()
        cols, scene = self._cols, self._scene_cols
        touched: set[int] = set()
        for kind, payload, t_arr in items:
            if kind.startswith("tel:"):
                self._telemetry(kind[4:], payload, cols, touched)
            elif kind.startswith(("tx:", "rx:")):
                self._sample(kind[:2], kind[3:], payload, t_arr, cols)
        long = self.full_k is not None and self.match._newest >= self.full_k
        for n in sorted(touched):
            if n >= self.scene_next and n in self.rows["operator"] and n in self.rows["slave"]:
                self._scene(n, scene)
                self.scene_next = n + (max(self.scene_every, self.long_every) if long else self.scene_every)
        self._trim()
        self._handles += 1
        if long and not flush and self._handles % LONG_SEND:
            return
        if self.full_k is not None and self.long_every > 1:
            cols.decimate(self.full_k, self.long_every)
        if self.match.n != self.metrics.get("steps"):  # the panel follows the run (once per send)
            self._metrics(final=False, k=max(self.match._newest, 0))
        self.counts["scalars"] += cols.send(self.rec, self.Ts)
        scene.send(self.rec, self.Ts, self.F_ref)
        self._cols = None

    def _telemetry(self, role: str, payload: bytes, cols: Any, touched: set[int]) -> None:
        try:
            t = unpack(payload)
        except TelemetryError as e:
            self.tel_rejected[e.reason] = self.tel_rejected.get(e.reason, 0) + 1
            return
        if t.role != role:
            self.tel_rejected["wrong_role"] = self.tel_rejected.get("wrong_role", 0) + 1
            return
        self.counts["telemetry"] += 1
        prev = self.last_seq.get(role)
        if prev is not None and t.seq > prev + 1:
            self.gaps[role] = self.gaps.get(role, 0) + t.seq - prev - 1
        self.last_seq[role] = t.seq  # a restarted channel starts again at 1
        fields = FIELDS[role]
        for name, col in t.cols.items():
            path = fields.get(name)
            if path is None:
                continue  # a newer sender's extra field
            for k, v in zip(t.k, col, strict=True):
                cols.add(path, k, v)
            if path in self.rl.COUNTER_PATHS and path not in self.moved and any(v for v in col if v):
                self.moved.add(path)
                self._blueprint()
        if role == "slave" and "e" in t.cols:
            for k, v in zip(t.k, t.cols["e"], strict=True):
                cols.add("/control/e_mm", k, None if v is None else 1e3 * v)
        keep = self.rows.get(role)
        if role == "slave":
            for k, v in zip(t.k, t.cols.get("x_s", []), strict=False):
                if v is not None and 0 <= k < len(self.x_s):
                    self.x_s[k] = v
        pair = None if self.samples else {"operator": ("x_m", self.match.master), "slave": ("x_s", self.match.slave)}.get(role)
        for i, k in enumerate(t.k):
            row = {n: c[i] for n, c in t.cols.items()}
            self.last[role].update({n: v for n, v in row.items() if v is not None})
            if pair is not None and row.get(pair[0]) is not None:
                self._tracking(pair[1](k, row[pair[0]]), cols)
            if keep is not None:
                keep[k] = row
                touched.add(k)
            if role == "slave" and row.get("x_m_pred") is not None:
                for name, kk, v in self.match.prediction(k, row["x_m_pred"]):
                    cols.add(f"/tracking/{name}", kk, v)
        if t.events:
            self._events(role, t.events)
        if t.done:
            self.done.add(role)
            self.final[role] = t.final

    def _sample(self, side: str, d: str, payload: bytes, t_arr: float, cols: Any) -> None:
        s = self.decoders[f"{side}:{d}"](payload)
        if s is None:
            return
        self.counts["samples"] += 1
        if side == "rx":
            t0 = self.tx_t[d].get(s.k)
            if t0 is not None:
                cols.add(f"/network/{d}/channel_transit", s.k, t_arr - t0)
            return
        self.tx_t[d].setdefault(s.k, t_arr)
        if isinstance(s, MasterSample):
            self._tracking(self.match.master(s.k, s.x_m), cols)
        elif isinstance(s, SlaveSample):
            self._tracking(self.match.slave(s.k, s.x_s), cols)

    def _tracking(self, out: list[tuple[str, int, float]], cols: Any) -> None:
        for name, k, v in out:
            cols.add(f"/tracking/{name}", k, v)
            if name == "error":
                cols.add("/tracking/rms_error", k, self.match.rms)

    def _events(self, role: str, events: list[dict]) -> None:
        rr = self.rl.rr
        for ev in events:
            n = ev.get("n")
            if n is None and isinstance(ev.get("t_s"), (int, float)):
                n = round(ev["t_s"] / self.Ts)
            n = int(n) if isinstance(n, (int, float)) else 0
            self.rec.set_time(self.rl.STEP, sequence=n)
            self.rec.set_time(self.rl.SIM_TIME, duration=n * self.Ts)
            kind = str(ev.get("kind"))
            level = "WARN" if kind in ("hold_entered", "peer_lost", "saturation", "delay_beyond_h", "clock_step",
                                       "wall_clock_step", "signal") else "INFO"
            self.rec.log(f"/events/{ev.get('role', role)}", rr.TextLog(f"{kind}: {ev.get('detail', '')}", level=level))
            self.counts["events"] += 1

    def _scene(self, n: int, scene: Any) -> None:
        items = scene_items(self.rows["operator"][n], self.rows["slave"][n], self.scale)
        xs = [it["center"][0] for it in items.values() if it.get("kind") == "box"]
        out = [x for x in xs if not self.workspace.holds(x)]
        if out:  # the motion left the scenario's range (an override, a console): wider bounds, longer rails
            for x in out:
                self.workspace = self.workspace.grown(x)
            self.rl.log_scene_static(self.rec, self.workspace.rail)
            self._blueprint()
        scene.add(n, items)

    def _trim(self) -> None:
        for d in (*self.rows.values(), *self.tx_t.values()):
            if len(d) > 4000:
                for k in sorted(d)[: len(d) - 2000]:
                    del d[k]

    def finish(self) -> None:
        """Final metrics at the last step, with max |x_s - teleop sim| when the slave trace is whole."""
        k = max(self.match._newest, 0)
        self.diff_vs_sim = _vs_sim(self.scen, self.x_s)
        self._metrics(final=True, k=k)


def run(args: argparse.Namespace) -> int:
    from ..core.scenario import load, with_overrides

    try:
        scen = with_overrides(load(args.scenario), args.controller, args.motion)
        if args.duration is not None:
            from dataclasses import replace

            scen = replace(scen, duration=args.duration)
        keys = Keys(args.name, direct=args.direct)
    except ValueError as e:
        print(f"teleop monitor: {e}", file=sys.stderr)
        return 2
    with contextlib.suppress(OSError):
        os.nice(args.nice)  # the control loops win the CPU
    import rerun as rr

    from . import rerun_log as rl

    rid = args.recording_id or f"teleop-{args.name}"
    rec = rr.RecordingStream(rl.APP_ID, recording_id=rid)
    viewer = _set_sinks(args, rec, rid)
    window = args.window  # None: the whole run (a cursor-relative window drew nothing live in the 0.41 web viewer)
    roles = ("operator", "slave") + (() if args.direct else ("channel",))
    try:
        session = open_session(SessionOptions.from_args(args), "viewer")
    except SessionError as e:
        print(f"teleop monitor: {e}", file=sys.stderr)
        rec.disconnect()
        return 3
    stop = threading.Event()
    stop_on_signals(lambda _names: stop.set())  # not a handler that sets it: that hung on the Event's lock
    inbox = _Inbox()
    subs = _subscribe(session, keys, roles, inbox, args.direct, reads_samples(scen.Ts))
    mon = Monitor(rec, scen, roles, window, full_s=args.full_s)
    print(f"teleop monitor: watching teleop/{args.name} (recording {rid})", file=sys.stderr, flush=True)
    t_end = time.time() + (args.max_s if args.max_s is not None else scen.duration + 120.0)
    status = session.declare_publisher(keys.status("monitor"))
    try:
        _watch(mon, inbox, status, roles, stop, t_end)
    finally:
        for s in subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        mon.finish()
        with contextlib.suppress(Exception):
            session.close()
        _report(mon, inbox)
        _close_recording(args, rec, viewer, stop)
    return 0


def _watch(mon: Monitor, inbox: _Inbox, status: Any, roles: tuple[str, ...], stop: threading.Event,
           t_end: float) -> None:
    """Hand the inbox to the monitor every SEND_EVERY cycles until every role is done, t_end or a signal;
    say "ready" every 5 cycles meanwhile."""
    ready = msgpack.packb({"role": "monitor", "state": "ready"})
    cycle = 0
    while not stop.wait(CYCLE_S):
        if cycle % 5 == 0:  # `teleop run` starts the run once the monitor is subscribed
            with contextlib.suppress(Exception):
                status.put(ready)
        cycle += 1
        if cycle % SEND_EVERY == 0:
            mon.handle(inbox.take())
        if set(roles) <= mon.done or time.time() > t_end:
            break
    mon.handle(inbox.take(), flush=True)


def _set_sinks(args: argparse.Namespace, rec: Any, rid: str) -> Any:
    """The recording's sinks: --save, the viewer started for --viewer / --serve-web (returned, or None),
    --rerun-connect when reachable, else a file in the output folder. A viewer or URL that fails is
    said on stderr and skipped."""
    import rerun as rr

    out = args.out or (args.save.parent if args.save is not None else Path("."))
    sinks: list[Any] = []
    if args.save is not None:
        args.save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(args.save))
    viewer = _start_viewer(args, out)
    if viewer is not None:
        sinks.append(rr.GrpcSink(viewer.grpc_url))
    if args.rerun_connect and _remote_ok(args):
        sinks.append(rr.GrpcSink(args.rerun_connect))
    if not sinks:
        path = out / f"{rid}.rrd"
        print(f"teleop monitor: no viewer and no file; saving to {path}", file=sys.stderr)
        sinks.append(rr.FileSink(path))
    rec.set_sinks(*sinks)
    return viewer


def _start_viewer(args: argparse.Namespace, out: Path) -> Any:
    from . import rerun_log as rl

    if not (args.viewer or args.serve_web):
        return None
    try:
        viewer = rl.start_viewer("web" if args.serve_web else "native", out / "viewer.log", bind=args.bind,
                                 grpc_port=args.grpc_port, web_port=args.web_port, nice=args.nice,
                                 detach=args.viewer)
    except RuntimeError as e:
        print(f"teleop monitor: {e}; going on without it", file=sys.stderr, flush=True)
        return None
    if viewer.web_url:
        print(f"teleop monitor: web viewer at {viewer.web_url}", file=sys.stderr, flush=True)
    print(f"teleop monitor: the viewer's log is {viewer.log}", file=sys.stderr, flush=True)
    return viewer


def _remote_ok(args: argparse.Namespace) -> bool:
    from . import rerun_log as rl

    why = rl.probe_url(args.rerun_connect, PROBE_S)
    if why is not None:
        print(f"teleop monitor: cannot reach --rerun-connect {args.rerun_connect}: {why}; going on without it"
              + (f", still saving {args.save}" if args.save else ""), file=sys.stderr, flush=True)
    return why is None


def _subscribe(session: Any, keys: Keys, roles: tuple[str, ...], inbox: _Inbox, direct: bool,
               samples: bool = True) -> list[Any]:
    """Telemetry of every role and (samples: see reads_samples) the samples as sent (and, through a
    channel, as relayed)."""
    subs = [session.declare_subscriber(telemetry_key(keys.prefix, r), inbox.cb(f"tel:{r}")) for r in roles]
    if not samples:
        return subs
    subs += [session.declare_subscriber(keys.ms_tx, inbox.cb("tx:ms")),
             session.declare_subscriber(keys.sm_tx, inbox.cb("tx:sm"))]
    if not direct:
        subs += [session.declare_subscriber(keys.ms_rx, inbox.cb("rx:ms")),
                 session.declare_subscriber(keys.sm_rx, inbox.cb("rx:sm"))]
    return subs


def _report(mon: Monitor, inbox: _Inbox) -> None:
    print(f"teleop monitor: logged {mon.counts['scalars']} values, {mon.counts['telemetry']} telemetry "
          f"messages, {mon.counts['samples']} samples, {mon.counts['events']} events; "
          f"telemetry missed {sum(mon.gaps.values())}, rejected {sum(mon.tel_rejected.values())}, "
          f"queue dropped {inbox.dropped}; RMS error {1e3 * mon.match.rms:.2f} mm over {mon.match.n} steps; "
          f"cpu {_cpu_s():.2f} s",
          file=sys.stderr, flush=True)


def _close_recording(args: argparse.Namespace, rec: Any, viewer: Any, stop: threading.Event) -> None:
    """Flush every sink, keep a web viewer serving when asked (until a signal), then let go of the viewer."""
    try:
        rec.flush(timeout_sec=10.0)
    except RuntimeError as e:  # a viewer that went away: the file has it
        print(f"teleop monitor: not every sink got the data: {e}", file=sys.stderr)
    if viewer is not None and args.serve_web and args.keep_serving and not stop.is_set():
        print("teleop monitor: the web viewer keeps serving this run; Ctrl-C to stop", file=sys.stderr)
        stop.wait()
    rec.disconnect()
    if viewer is not None and not args.viewer:
        viewer.stop()


def _cpu_s() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# steps of `teleop sim` (no poles) run at the start for the scene's bounds: paper-1's 800 in 0.11 s, 20 s of
# paper-1-1khz in 1.7 s on the loaded 2-core machine, beside the slave's own start (docs/rerun.md "Scene")
WORKSPACE_SIM_STEPS = 20_000
WORKSPACE_SIM_S = 60.0


def scenario_workspace(scen: Any) -> Workspace:
    """The scene's fixed bounds: the range x_m, x_s and x̂_m reach in ``teleop sim`` of the scenario's
    first WORKSPACE_SIM_STEPS steps (monitor_core.Workspace adds the anchor and the margins); the
    monitor widens them if the live motion goes further. A scenario that cannot be simulated: ±0.5 m."""
    from dataclasses import replace

    from ..core.sim import simulate

    try:
        # at most a minute of the scenario: a console run's hour of dgpc-qp would cost the monitor 8 s of CPU
        # at the run's start, beside the loops and a browser on two cores
        n = min(scen.steps, WORKSPACE_SIM_STEPS, round(WORKSPACE_SIM_S / scen.Ts))
        tr = simulate(replace(scen, duration=n * scen.Ts), check=False, poles=False).traces
        xs = np.concatenate([np.asarray(tr[k], dtype=float) for k in ("x_m", "x_s", "x_m_pred") if k in tr])
        xs = xs[np.isfinite(xs)]
        if len(xs):
            return Workspace.around(float(xs.min()), float(xs.max()))
    except Exception as e:  # noqa: BLE001 - a view's bounds, not a reason to lose the recording
        print(f"teleop monitor: the scene's bounds without teleop sim ({e}): ±0.5 m, widened as the run goes",
              file=sys.stderr)
    return Workspace.around(-0.5, 0.5)


def _vs_sim(scen: Any, x_s: np.ndarray) -> float | None:
    """max |x_s - x_s(teleop sim)| over a gap-free slave trace from step 0 (NaN: not received; None
    when there is a gap, or a step beyond the array's XS_MAX)."""
    seen = np.flatnonzero(~np.isnan(x_s))
    n = int(seen[-1]) + 1 if len(seen) else 0
    if n < 2 or len(seen) != n:
        return None
    from ..core.sim import simulate

    try:
        from dataclasses import replace

        sim = simulate(replace(scen, duration=n * scen.Ts), check=False)
    except Exception:  # noqa: BLE001 - a metric, not a reason to lose the recording
        return None
    ref = sim.traces["x_s"][:n]
    got = x_s[:n]
    d = np.abs(got - ref)
    return float(d.max()) if np.all(np.isfinite(d)) else math.nan
