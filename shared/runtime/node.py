"""What the three processes share: CLI options, the Zenoh session, the start handshake, status
messages, the playout worker, clock tracking, telemetry for the monitor, and the per-process result
files. No Rerun here: `teleop monitor` (shared/views/monitor.py) is the only process that imports it.
Thin wiring only; the logic lives in the pure core."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import resource
import secrets
import sys
import threading
import time
import zipfile
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import msgpack
import numpy as np

from ..core.auth import NONCE_LEN, AuthError, SampleAuth, Seal, is_sealed, peek
from ..core.clocksync import ClockEstimator
from ..core.forces import ForceProfile
from ..core.playout import (
    ACCEPTED,
    AHEAD_MIN,
    AHEAD_S,
    MAX_AGE_S,
    MAX_FUTURE_S,
    WINDOW,
    Late,
    Mailbox,
    RecentCopies,
    Taken,
    resolve_quantiles,
)
from ..core.protocol import REASONS, Decoder, Keys
from ..core.samples import MasterState, SlaveState
from ..core.scenario import Scenario, load, with_overrides
from .frontdoor import add_controller_args, seconds
from .liveness import Liveness
from .procs import stop_on_signals
from .results import ResultsServer, open_run_folder, run_id
from .rt import (
    GcPauses,
    WallWatch,
    add_rt_args,
    lower_this_thread,
    prepare_loop,
    realtime_from_args,
    wall_minus_monotonic,
)
from .rt import sleep as rt_sleep
from .session import ClockClient, SessionError, SessionOptions, open_session, serve_clock
from .status import StatusReader, pack_status, status_seal
from .telemetry import TelemetryPublisher, telemetry_key

ROLES = ("operator", "channel", "slave")
S = TypeVar("S", MasterState, SlaveState)


def add_common_args(p: argparse.ArgumentParser, role: str) -> None:
    p.add_argument("--scenario", default="paper-1", help="built-in name or TOML file")
    p.add_argument("--name", default="default", help="session/robot name in the key expressions")
    p.add_argument("--duration", type=seconds, default=None, help="seconds (default: the scenario's)")
    p.add_argument("--out", type=Path, default=None, help="folder for this run's results (this folder itself)")
    p.add_argument("--runs-dir", type=Path, default=None, metavar="DIR",
                   help="results of each run in DIR/<run-id>/ (never overwritten; DIR/latest: the newest), "
                        "served over Zenoh on teleop/<name>/results/<role>")
    p.add_argument("--serve-results", type=seconds, default=0.0, metavar="S",
                   help="after the run, stay up S seconds serving its results over Zenoh (for `teleop "
                        "summarize --session NAME --connect ...`); SIGTERM ends the wait")
    if role in ("channel", "slave"):
        p.add_argument("--repeat", action="store_true",
                       help="a service: run session after session (a fresh process each, waiting for the "
                            "next start without limit), serving the results in --runs-dir meanwhile")
    p.add_argument("--skip-run", action="append", default=[], metavar="RUN_ID", help=argparse.SUPPRESS)
    p.add_argument("--instance", type=int, default=1, metavar="N",
                   help="N > 1: a restarted process; its results are ROLE-N.json/.npz (default 1: ROLE.*)")
    if role == "operator":
        p.add_argument("--force-csv", type=Path, default=None, metavar="FILE",
                       help="operator force F_h from a CSV with columns t,F_h (s, N), as in `teleop sim`")
    add_controller_args(p)
    p.add_argument("--recording-id", default=None, help=argparse.SUPPRESS)  # the monitor names the recording now
    p.add_argument("--no-telemetry", "--no-rerun", dest="no_telemetry", action="store_true",
                   help="publish no telemetry for the monitor (teleop/<name>/telemetry/<role>)")
    p.add_argument("--direct", action="store_true", help="no channel: subscribe to the peer's tx key")
    p.add_argument("--playout-h", type=playout_h_arg, default=None, metavar="S|auto",
                   help="constant playout delay h (s), or auto (adapted to the measured delay, both ends: "
                        "docs/adaptive-h.md); default: the scenario's [playout] h, else its delay toward this process")
    p.add_argument("--lead", action="store_true",
                   help="start the run when the peers are ready (what `teleop run` does itself)")
    p.add_argument("--wait-start", type=float, default=60.0, help="seconds to wait for the start message")
    p.add_argument("--sample-key", type=Path, default=None, metavar="FILE",
                   help="HMAC key ring shared by operator, slave and leader: seal what is sent, accept only "
                        "sealed samples and control messages (`teleop keygen FILE`; the channel needs none; "
                        "default: the key in $TELEOP_SAMPLE_KEY, which `teleop run` sets)")
    p.add_argument("--insecure", action="store_true",
                   help="run unsealed: no sample key, samples and control messages unauthenticated")
    SessionOptions.add_arguments(p)
    add_rt_args(p)  # --realtime, --rt-priority, --rt-threads


def playout_h_arg(value: str) -> float | str:
    """--playout-h: seconds, or auto."""
    if value == "auto":
        return value
    try:
        return float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r}: give seconds or auto") from None


def sample_publisher(session: Any, key: str) -> Any:
    """The publisher of a sample stream: express (no batching delay), Zenoh's REAL_TIME priority (its
    queues are apart from the default ones a flooding client uses) and congestion control BLOCK.
    Why BLOCK (issue 8): when a receiver is flooded, its link from the router backs up; the router
    then drops DROP-marked messages after a millisecond while a flooder's BLOCK-marked puts wait, so
    genuine samples were the ones lost (2 of 320 under the fuzzer at 2000 msg/s, and back-to-back
    channel duplicates). With BLOCK they queue at the router instead; a put blocks only while this
    process's own link to the router is full."""
    import zenoh

    return session.declare_publisher(key, express=True, priority=zenoh.Priority.REAL_TIME,
                                     congestion_control=zenoh.CongestionControl.BLOCK)


def direct(cb: Callable[[Any], None]) -> Any:
    """A subscriber callback run on Zenoh's own receiving thread (`indirect=False`) instead of
    being handed to a Python thread of zenoh-python's: one thread wake-up and GIL hand-over less per
    sample. Only for callbacks that never block (decode, push under a short lock)."""
    import zenoh

    return zenoh.handlers.Callback(cb, indirect=False)


def ctl_key(keys: Keys) -> str:
    return f"{keys.prefix}/ctl"


@dataclass
class Start:
    epoch: float      # in the leader's clock (operator's clock when it leads)
    steps: int
    leader: str
    nonce: bytes = b""  # the run's nonce: bound into every sample's tag (shared/core/auth.py)
    sealed: bool = False
    # the operator's playout delay in samples (its --playout-h), which the slave's concealment and
    # master prediction need (F_e as felt at the master); None: the scenario's delay_sm
    d_sm: int | None = None
    netctl: str | None = None  # the role the leader lets change the network live (the console's), or none


# a start whose epoch is further than this from the receiver's clock (beyond the run's own length
# in the past) is refused: a replayed start of an old run
START_SKEW_S = 60.0
# the operator and the slave never join a run this long under way (the leader republishes its start
# every 0.5 s): their loops would run the missed steps at once. A restarted channel may (it rejoins).
UNDER_WAY_S = 1.0
# a start copy (sealed: its `t`, when the leader put it, is in the tag) older or newer than this is
# refused: the leader republishes every 0.5 s, so a genuine late joiner always has a fresh one
START_WINDOW_S = 10.0
_TAKEN_NONCES: OrderedDict[tuple[str, str, bytes], None] = OrderedDict()  # (session, role, nonce), recent
MAX_D_SM = 1_000_000
# exact copies recognised before decoding (PlayoutWorker._known_copy): the last RECENT_COPIES payloads
# of at most RECENT_MAX_BYTES (a sealed sample is ~100-200 bytes), at most ~2 MB per receiver
RECENT_COPIES = 4096
RECENT_MAX_BYTES = 512
# refusals that depend on the bytes alone (decoding, MAC): the same copy is refused the same way
DETERMINISTIC_REFUSALS = frozenset(REASONS) | {"unsigned", "bad_mac"}  # a start's d_sm beyond this (1000 s at 1 kHz) is refused as malformed
TX_DIRECTION = {"operator": "ms", "slave": "sm"}


class Node:
    """Session, clock service, status publisher and start handshake of one role."""

    def __init__(self, role: str, args: argparse.Namespace):
        self.role = role
        self.args = args
        self.scen: Scenario = with_overrides(load(args.scenario), getattr(args, "controller", None),
                                             getattr(args, "motion", None))
        if args.duration is not None:
            from dataclasses import replace

            self.scen = replace(self.scen, duration=args.duration)
        if getattr(args, "playout_h", None) == "auto":  # --playout-h auto: [playout] h = "auto" (issue 22)
            from dataclasses import replace

            self.scen = replace(self.scen, playout=replace(self.scen.playout, h="auto"))
            self.scen.validate()
        self.on_h_change: Callable[[dict], str | None] | None = None  # an adaptive playout's (adaptive_rt.py)
        self.keys = Keys(args.name, direct=args.direct)
        # the channel relays bytes and needs no key; a key ring it is given (`teleop run` passes it)
        # only verifies the console's live network changes (on_net_ctl)
        self.key_ring = _key_ring(role, args)
        self.auth = self.key_ring if role in TX_DIRECTION else None
        self.on_net_ctl: Callable[[bytes, dict], str | None] | None = None
        self._ctl_seal = self.auth.bind(self.keys.name, b"", "ctl") if self.auth is not None else None
        self._tx_seal: Seal | None = None
        self.ctl_rejected: dict[str, int] = {}
        self._status_seal = status_seal(self.auth, self.keys.name)  # sealed status (shared/runtime/status.py)
        self.status_reader = StatusReader(self.auth, self.keys.name)  # the leader's wait_start reads with it
        self._nonce = secrets.token_bytes(NONCE_LEN)  # used when this process leads the start
        self.out: Path | None = args.out
        self.runs_dir: Path | None = getattr(args, "runs_dir", None)
        if self.out is not None and self.runs_dir is not None:
            raise ValueError("give --out DIR (this run's folder) or --runs-dir DIR (a folder per run), not both")
        self.run_id: str | None = None
        self.stop = threading.Event()
        self.signalled = threading.Event()  # a stop signal (not the leader's stop message)
        # the start's epoch in this host's clock (the slave sets one that uses its offset estimate)
        self.local_epoch: Callable[[float, str], float] = lambda epoch, leader: epoch
        self.start_d_sm: int | None = None  # a leading operator puts its playout delay in the start
        self.start_netctl: str | None = None  # ... and names itself for live network changes (its console)
        self.telem: TelemetryPublisher | None = None
        self._ckpt: _CheckpointWriter | None = None
        self.session = open_session(SessionOptions.from_args(args), role,
                                    on_wait=lambda m: print(f"teleop {role}: {m}", file=sys.stderr, flush=True))
        self._closers: list[Callable[[], Any]] = []
        try:
            self._setup(role, args)
        except BaseException:
            self.close()  # the session and whatever was declared on it: nothing leaks on a refusal
            raise

    def _setup(self, role: str, args: argparse.Namespace) -> None:
        self._clock_q = serve_clock(self.session, self.keys.clock(role))
        self._status_pub = self.session.declare_publisher(self.keys.status(role))
        self._start: Start | None = None
        self._start_ev = threading.Event()
        self._ctl_sub = self.session.declare_subscriber(ctl_key(self.keys), self._on_ctl)
        self._final: dict = {}
        self._announce_done: threading.Event | None = None
        self.results = ResultsServer(self.keys.prefix, role, roots=[self.runs_dir] if self.runs_dir else [])
        self.results.declare(self.session)
        self.on_close(self.results.close)
        if getattr(args, "force_csv", None) is not None:
            from dataclasses import replace

            self.scen = replace(self.scen, force=ForceProfile.from_csv(args.force_csv))
        inst = getattr(args, "instance", 1)
        self.stem = role if inst <= 1 else f"{role}-{inst}"  # result file names
        self.events: list[dict] = []  # see event()
        self._n: int | None = None  # the last step passed to checkpoint()
        self._ckpt_t = -float("inf")
        self._traces_t = -float("inf")
        self._traces_n: int | None = None
        self._ckpt_ms: list[float] = []
        self._ckpt = _CheckpointWriter(self._write)  # serialises and writes off the loop thread
        self.loop_gate: Callable[[], None] | None = None  # the control loop's Ticker.gate, once it runs
        self.liveness = Liveness(self.session, self.keys.name, role, ROLES)  # token teleop/<name>/alive/<role>
        self.on_close(self.liveness.close)
        self.realtime = realtime_from_args(args, role)  # --realtime: SCHED_FIFO + mlockall, docs/liveness-and-clocks.md

    # ---- lifecycle ------------------------------------------------------------------------------
    def install_signals(self) -> None:
        """SIGINT, SIGTERM and SIGHUP (orchestrator gone, terminal closed) stop the loop; the role then
        writes its results as on a normal end.

        The stop is set from a thread of its own (procs.stop_on_signals: a Python handler that set the
        Event could deadlock on the Event's lock)."""
        def on_stop(names: list[str]) -> None:
            self.signalled.set()
            if not self.stop.is_set():
                self.stop.set()
                self.event("signal", f"stopped by {names[0]}")

        stop_on_signals(on_stop)

    def _on_ctl(self, sample: Any) -> None:
        # a bad control message is counted and ignored, never fatal (docs/protocol.md, "Control")
        why = "internal"
        with contextlib.suppress(Exception):
            why = self._ctl(sample.payload.to_bytes())
        if why:
            self.ctl_rejected[why] = self.ctl_rejected.get(why, 0) + 1

    def _ctl(self, data: bytes) -> str | None:
        """Obey one control message, or say why not."""
        raw = data
        if self._ctl_seal is not None:
            try:
                data = self._ctl_seal.open(data)
            except AuthError as e:
                # the console's live network changes are sealed for the channel ("netctl"), not as ctl:
                # not for this role, so neither obeyed nor counted as a refusal
                with contextlib.suppress(Exception):
                    if self.role != "channel" and msgpack.unpackb(peek(data), raw=False).get("cmd") == "net":
                        return None
                return e.reason
        sealed = is_sealed(data) if self._ctl_seal is None else True
        msg = msgpack.unpackb(peek(data) if self._ctl_seal is None else data, raw=False)
        if not isinstance(msg, dict):
            return "not_map"
        cmd = msg.get("cmd")
        if cmd == "net":  # a live network change: the channel's alone (verified there, with its key ring)
            if self.role != "channel":
                return None
            return self.on_net_ctl(raw, msg) if self.on_net_ctl is not None else "no_net_control"
        if cmd == "start":
            return self._ctl_start(msg, sealed)
        if cmd == "stop":
            st = self._start
            # only the leader of this run: its nonce and its name; a keyless channel cannot check a
            # sealed stop, so it stops on its own end or on SIGTERM (teleop run sends it one)
            if st is None or msg.get("nonce", b"") != st.nonce or msg.get("leader") != st.leader:
                return "not_this_run"
            if st.sealed and self.auth is None:
                return "unverifiable"
            self.stop.set()
            return None
        if cmd == "h_change":  # an adaptive playout's agreed switch (adaptive_rt.py); others ignore it
            st = self._start
            if self.on_h_change is None:
                return None
            if st is None or msg.get("nonce", b"") != st.nonce:
                return "not_this_run"
            return self.on_h_change(msg)
        return "unknown_cmd"

    @property
    def run_start(self) -> Start | None:
        """The start this process took (None before it)."""
        return self._start

    def _ctl_start(self, msg: dict, sealed: bool) -> str | None:
        """Take the run's start, or say why not. Replays: a sealed start must carry `t` (when this copy
        was put, leader's clock) within START_WINDOW_S of this host's clock, and a nonce is taken once
        per process and role (`replayed_start`). The window is checked before the leader's republished
        copies are ignored, so a replay during the run is counted too."""
        epoch, steps, nonce = float(msg["epoch"]), int(msg["steps"]), msg.get("nonce", b"")
        if not isinstance(nonce, bytes) or (self.auth is not None and len(nonce) != NONCE_LEN):
            return "bad_nonce"
        now = time.time()
        if not (-START_SKEW_S - steps * self.scen.Ts < epoch - now < START_SKEW_S):
            return "stale_start"
        leader = str(msg.get("leader", ""))
        t = msg.get("t")
        if t is not None or sealed:
            if type(t) not in (int, float) or not math.isfinite(t):
                return "stale_start"  # a sealed start without its time (an old leader's, or a forgery)
            if abs(self.local_epoch(float(t), leader) - now) > START_WINDOW_S:
                return "stale_start"  # a copy put more than the window ago: a replay
        if self._start is not None:
            return None  # the leader republishes it; the first one is the run's
        d_sm = msg.get("d_sm")
        if d_sm is not None and (type(d_sm) is not int or not 0 <= d_sm <= MAX_D_SM):
            return "bad_d_sm"
        if run_id(epoch, nonce) in (getattr(self.args, "skip_run", None) or []):
            return "skipped_run"  # --repeat: the run a crashed predecessor was in
        if self.role != "channel" and leader != self.role and self.local_epoch(epoch, leader) < now - UNDER_WAY_S:
            return "under_way"
        seen = (self.keys.name, self.role, nonce)
        if nonce and seen in _TAKEN_NONCES:
            return "replayed_start"  # this process took that run's start already
        if nonce:
            _TAKEN_NONCES[seen] = None
            while len(_TAKEN_NONCES) > 1024:
                _TAKEN_NONCES.popitem(last=False)
        netctl = msg.get("netctl")
        self._start = Start(epoch, steps, leader, nonce, sealed, d_sm, netctl if isinstance(netctl, str) else None)
        self._tx_seal = (self.auth.bind(self.keys.name, nonce, TX_DIRECTION[self.role])
                         if self.auth is not None and self.role in TX_DIRECTION else None)
        self._start_ev.set()
        return None

    def opener(self, direction: str) -> Seal | None:
        """After the start: the Seal that opens the peer's samples of this run (None: unsealed)."""
        if self.auth is None or self._start is None:
            return None
        return self.auth.bind(self.keys.name, self._start.nonce, direction)

    @property
    def status_unreadable(self) -> int:
        """Status messages the leader's wait_start refused (unreadable, or forged in a sealed run)."""
        return sum(self.status_reader.counts().values())

    def publish_status(self, **fields: Any) -> None:
        fields.setdefault("role", self.role)
        fields.setdefault("t", time.time())
        self._status_pub.put(pack_status(self._status_seal, fields))

    def wait_start(self, peers: list[str] | None = None,
                   before_start: Callable[[], Any] | None = None) -> Start | None:
        """Announce readiness until the start message arrives (or lead it when --lead: once every
        peer is ready, call before_start, then publish the start)."""
        deadline = time.time() + self.args.wait_start
        ready: set[str] = set()
        sub = None
        if self.args.lead:
            def on_status(s: Any) -> None:  # refusals counted by the reader, never raised into Zenoh
                m = self.status_reader.read(s)
                if m is not None and m.get("state") == "ready":
                    ready.add(m.get("role"))
            sub = self.session.declare_subscriber(f"{self.keys.prefix}/status/*", on_status)
        try:
            while not self.stop.is_set() and time.time() < deadline:
                self.publish_status(state="ready")
                if self.args.lead and set(peers or []) <= ready:
                    if before_start is not None:
                        before_start()
                        before_start = None
                    publish_start(self.session, self.keys, self.scen.steps, leader=self.role,
                                  nonce=self._nonce, auth=self.auth, d_sm=self.start_d_sm,
                                  netctl=self.start_netctl)
                if self._start_ev.wait(0.2):
                    if self.args.lead and self._start is not None and self._start.leader == self.role:
                        self.announce_start(self._start)
                    self._started(self._start)
                    return self._start
            return None
        finally:
            if sub is not None:
                sub.undeclare()

    def tick_events(self, n: int, ticker: Any, tracker: ClockTracker) -> bool:
        """Once per tick: this host's wall-clock steps (the ticks run on CLOCK_MONOTONIC), the clock
        estimator's re-basings after a step of either clock, and the peers' liveness changes, each
        recorded as an event at step n. True when the offset re-based: the caller re-applies it."""
        for ev in ticker.drain_events():
            self.event("wall_clock_step", f"{ev['step_s']:+.3f} s", n=n)
        stepped = False
        for ev in tracker.drain_events():
            self.event("clock_step", f"{ev['step_s']:+.3f} s ({ev['cause']} clock)", n=n)
            stepped = True
        for ev in self.liveness.drain_events():  # peer_seen / peer_lost / peer_back
            if ev["kind"] != "peer_seen":
                self.event(ev["kind"], ev["role"], n=n)
        return stepped

    def peer_alive(self, peers: tuple[str, ...]) -> bool | None:
        """False when a peer's liveliness token is gone (the supervisor then holds at once), else None
        (unknown or alive: the samples decide)."""
        return False if any(self.liveness.alive(r) is False for r in peers) else None

    def _started(self, st: Start | None) -> None:
        """The run's id, and its folder: DIR/<run-id>/ under --runs-dir (a stem of our own in it), or
        --out served under the run's id."""
        if st is None:
            return
        self.run_id = run_id(st.epoch, st.nonce)
        if self.runs_dir is not None:
            self.out, self.stem = open_run_folder(self.runs_dir, self.run_id, self.role)
        elif self.out is not None:
            self.results.add_run(self.run_id, self.out)

    def endpoint(self) -> str:
        """Where this process joined the Zenoh network, for the journal line."""
        a = self.args
        eps = list(getattr(a, "connect", None) or [])
        if eps:
            return ", ".join(eps)
        return f"the endpoints of {a.zenoh_config}" if getattr(a, "zenoh_config", None) else "peer discovery"

    def journal_start(self, what: str) -> None:
        """One line when the run starts: role, run id, session, endpoint, then the role's own facts."""
        sealed = "" if self.role == "channel" else "; sealed" if self.auth is not None else "; UNSEALED (--insecure)"
        print(f"teleop {self.role}: run {self.run_id} of session {self.keys.name!r} via {self.endpoint()}: "
              f"{what}{sealed}", file=sys.stderr, flush=True)

    def journal_end(self, what: str) -> None:
        """One line when the run ends: the role's counts and figure, and where the results are."""
        where = f"; results in {self.out}" if self.out is not None else ""
        print(f"teleop {self.role}: run {self.run_id} ended: {what}{where}", file=sys.stderr, flush=True)

    def serve_results(self) -> None:
        """--serve-results S: stay up S seconds (a signal ends it) so `teleop summarize --session`
        can fetch this run's results over Zenoh."""
        s = float(getattr(self.args, "serve_results", 0.0) or 0.0)
        if s <= 0 or self.out is None or self.signalled.is_set():
            return
        self._end_telemetry()  # the monitor sees this role's end now, not when the wait is over
        print(f"teleop {self.role}: serving the results of run {self.run_id} on "
              f"{self.keys.prefix}/results/{self.role} for {s:g} s", file=sys.stderr, flush=True)
        self.signalled.wait(s)

    def _end_telemetry(self) -> None:
        if self.telem is not None:
            with contextlib.suppress(Exception):
                self.telem.close(final=self._final)  # done=True: the monitor knows this role ended
            self.telem = None

    def open_telemetry(self) -> None:
        """The telemetry publisher (shared/runtime/telemetry.py): one message about every 50 ms whatever Ts."""
        if self.args.no_telemetry:
            return
        self.telem = TelemetryPublisher(self.session, telemetry_key(self.keys.prefix, self.role), self.role,
                                        self.scen.Ts)

    def seal(self, payload: bytes) -> bytes:
        if self.auth is None:
            return payload
        if self._tx_seal is None:
            raise RuntimeError("seal() before the start message: the run's nonce is not known yet")
        return self._tx_seal.seal(payload)

    def log(self, step: int, values: dict[str, float]) -> None:
        """One telemetry row (field names: telemetry.FIELDS[role]); buffered, put every ~50 ms."""
        if self.telem is not None:
            self.telem.add(step, values)

    def write_result(self, result: dict, traces: dict[str, np.ndarray] | None = None) -> None:
        """The final ROLE.json (and ROLE.npz), replacing the last checkpoint atomically. The run has
        ended: a leader stops republishing its start."""
        if self._announce_done is not None:
            self._announce_done.set()
        if self.out is None or self._ckpt is None:
            return
        doc = dict(result)
        doc.setdefault("partial", False)
        doc.setdefault("run_id", self.run_id)
        doc.setdefault("scenario", str(self.args.scenario))  # what `teleop summarize` defaults to
        doc.setdefault("duration_s", self.scen.duration)
        if self.role in TX_DIRECTION:  # what `teleop summarize --session` reports as the run's sealing
            doc.setdefault("sealed", self.auth is not None)
            doc.setdefault("key_id", self.auth.key_id.hex() if self.auth is not None else None)
        self._final = {k: doc.get(k) for k in ("steps", "partial", "cpu_s", "timing") if k in doc}
        self._ckpt.final(doc, traces)  # after any checkpoint in flight; none is written after it

    # ---- crash safety: events, checkpoints, republished start -------------------------------------
    CHECKPOINT_S = 1.0

    def event(self, kind: str, detail: str = "", n: int | None = None) -> dict:
        """Record an event for ROLE.json's "events" (merged by summary.assemble): t_s = n * Ts, with n
        the step if given, else the last checkpointed step; None before the first."""
        m = n if n is not None else self._n
        ev = {"t_s": None if m is None else round(m * self.scen.Ts, 6), "n": n, "role": self.role, "kind": kind,
              "detail": detail}
        self.events.append(ev)
        if self.telem is not None:
            self.telem.events([ev])
        return ev

    def report_events(self, events: list[dict], done: int) -> int:
        """Tell the operator about events[done:] (a supervisor's): one stderr line each, and the
        monitor (telemetry "ev"). Returns the new count reported."""
        if len(events) <= done:
            return done
        for ev in events[done:]:
            print(f"teleop {self.role}: t = {ev['t_s']:.2f} s {ev['kind']}: {ev['detail']}", file=sys.stderr)
        if self.telem is not None:
            self.telem.events(events[done:])
        return len(events)

    def checkpoint(self, n: int, result: Callable[..., dict],
                   traces: Callable[[], dict[str, np.ndarray]] | None = None) -> bool:
        """Call once per loop iteration with n = steps done. At most once per CHECKPOINT_S of wall
        time: ROLE.json (result() with "partial": true, "steps": n) and ROLE.npz (traces()) are written
        atomically (temp file + os.replace): a kill -9 loses at most the last second. The loop thread
        only builds result() and takes the traces (views of steps < n, which no longer change); the
        JSON, the npz and the writes run on a writer thread (2-25 ms per checkpoint at 1 kHz, measured:
        tens of missed deadlines each when the loop did them). result(defer=True) leaves the medians and
        p99s to the writer thread too (playout.resolve_quantiles: 1-2 ms over 100 000-value windows, a
        missed 1 ms deadline every second when the loop did them). The loop-thread cost of each
        checkpoint is measured ("checkpoints" in the result). True when it handed one over.

        The traces go with a checkpoint at most once per CHECKPOINT_S x their size in MiB (every
        second while under 1 MiB: at 20 Hz always; a minute of 1 kHz traces, 6.7 MB, about every 7 s),
        so writing them costs about the same each second however long the run (whole every second,
        the writer's work grew to ~7 MB a second by the end of a 60 s 1 kHz run; the growth of late
        samples seen then had another cause, the channel's delay summary, see docs/one-khz.md)."""
        self._n = n
        now = time.monotonic()
        if self.out is None or now - self._ckpt_t < self.CHECKPOINT_S:
            return False
        self._ckpt_t = now
        t0 = time.perf_counter()
        doc = dict(result(defer=True))
        doc["steps"] = n
        doc["partial"] = True
        tr = traces() if traces is not None else None
        if tr is not None:
            mib = sum(a.nbytes for a in tr.values()) / 2**20
            if now - self._traces_t < self.CHECKPOINT_S * max(1.0, mib):
                tr = None  # the npz on disk is the previous one: its steps < the JSON's
            else:
                self._traces_t, self._traces_n = now, n
            doc["traces_steps"] = self._traces_n  # the rows of the npz on disk after this checkpoint
        self._ckpt.submit(doc, tr)
        self._ckpt_ms.append(1e3 * (time.perf_counter() - t0))
        return True

    def _write(self, doc: dict, traces: dict[str, np.ndarray] | None) -> None:
        """Serialise and write doc (and traces). A checkpoint (partial) does it in short pieces,
        each after loop_gate (set by the control loop: its Ticker.gate) or at least a GIL switch point,
        so the loop's process never waits behind it: 5-6 ms of this thread's CPU per checkpoint at
        1 kHz, which in one go delayed the loop's ticks by up to 10 ms every second."""
        assert self.out is not None
        partial = bool(doc.get("partial"))

        def piece() -> None:
            gate = self.loop_gate if partial else None  # read each time: None once the loop has ended
            if gate is not None:
                gate()
            else:
                rt_sleep(0)  # os.sched_yield without the GIL (time.sleep(0) is EINVAL under libfaketime)

        resolve_quantiles(doc, piece)
        self.out.mkdir(parents=True, exist_ok=True)
        events = list(doc.get("events") or [])
        events += [e for e in list(self.events) if e not in events]
        doc["events"] = events
        doc["checkpoints"] = {"count": len(self._ckpt_ms),
                              "loop_ms_max": max(self._ckpt_ms, default=0.0),
                              "loop_ms_mean": sum(self._ckpt_ms) / len(self._ckpt_ms) if self._ckpt_ms else 0.0,
                              "write_errors": self._ckpt.errors}
        chunks = []
        for i, c in enumerate(json.JSONEncoder(indent=2, default=_jsonable).iterencode(doc)):
            if i % 512 == 0:
                piece()
            chunks.append(c)
        _atomic_write(self.out / f"{self.stem}.json", ("".join(chunks) + "\n").encode())
        if traces is not None:
            _write_npz(self.out / f"{self.stem}.npz", traces, piece)

    def announce_start(self, start: Start, every_s: float = 0.5) -> None:
        """Leader: republish the start (same epoch, same steps) every every_s until close(), so a
        process that joins late (a restarted channel) gets it instead of waiting for a missed one."""
        done = threading.Event()

        def loop() -> None:
            while not done.wait(every_s):
                try:
                    publish_start(self.session, self.keys, start.steps, start.leader, epoch=start.epoch,
                                  nonce=start.nonce, auth=self.auth, d_sm=start.d_sm, netctl=start.netctl)
                except Exception:  # noqa: BLE001 - the session is closing
                    return

        threading.Thread(target=loop, name="start-announcer", daemon=True).start()
        self._announce_done = done  # write_result ends it: a finished run is not announced any more
        self.on_close(done.set)

    def close(self) -> None:
        for fn in reversed(self._closers):
            with contextlib.suppress(Exception):  # closing must go on
                fn()
        if self._ckpt is not None:
            self._ckpt.close()
        self._end_telemetry()
        self.session.close()

    def on_close(self, fn: Callable[[], Any]) -> None:
        self._closers.append(fn)


class _CheckpointWriter:
    """Writes checkpoints on its own thread: the newest one submitted wins (an older one still
    waiting is replaced, never queued), and final() writes the final result on the caller's thread
    after any write in flight, so no checkpoint lands after it. Write errors are counted."""

    def __init__(self, write: Callable[[dict, dict[str, np.ndarray] | None], None]) -> None:
        self._write = write
        self._lock = threading.Lock()  # held while a file is written
        self._cv = threading.Condition()
        self._pending: tuple[dict, dict[str, np.ndarray] | None] | None = None
        self._closed = False
        self.errors = 0
        self._lowered = False
        self._thread = threading.Thread(target=self._run, name="checkpoint-writer", daemon=True)
        self._thread.start()

    def submit(self, doc: dict, traces: dict[str, np.ndarray] | None) -> None:
        with self._cv:
            if not self._closed:
                self._pending = (doc, traces)
                self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._closed:
                    self._cv.wait()
                if not self._lowered:  # --realtime set every thread to the control path's priority
                    lower_this_thread()
                    self._lowered = True
                if self._closed:
                    return
                job, self._pending = self._pending, None
            with self._lock:
                with self._cv:
                    if self._closed:  # final() came first: it wins
                        return
                try:
                    self._write(*job)
                except Exception:  # noqa: BLE001 - a failed checkpoint must not end the run; counted
                    self.errors += 1

    def final(self, doc: dict, traces: dict[str, np.ndarray] | None) -> None:
        with self._cv:
            self._closed = True
            self._pending = None
            self._cv.notify_all()
        with self._lock:
            self._write(doc, traces)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._pending = None
            self._cv.notify_all()
        self._thread.join(5.0)


def run_role(role: str, args: argparse.Namespace, body: Callable[[Node], int]) -> int:
    """Open the role's node, run body, always close: one-line errors and distinct exit codes
    (2: bad configuration, 3: no session)."""
    if getattr(args, "repeat", False):
        from .repeat import run_repeated

        return run_repeated(role, args)
    try:
        node = Node(role, args)
    except SessionError as e:
        print(f"teleop {e}", file=sys.stderr)  # one line: "<role>: why - what to do"
        return 3
    except ValueError as e:
        print(f"teleop {role}: {e}", file=sys.stderr)
        return 2
    try:
        rc = body(node)
        node.serve_results()
        return rc
    except ValueError as e:
        print(f"teleop {role}: {e}", file=sys.stderr)
        return 2
    finally:
        node.close()


class RoleRun:
    """What the operator's and the slave's runs share: the peer's samples played out at constant h
    (rx, d), this end's sample publisher (pub), the peer's clock (tracker), the step loop, the traces,
    the CPU count. A subclass sets N, tr and ticker in begin(start) and implements tick(n), finish()."""

    def __init__(self, node: Node, rx_key: str, expect: type, tx_key: str, peer: str, default_h: float,
                 ext_len: int = 0) -> None:
        self.node = node
        node.install_signals()
        self.Ts, self.N = node.scen.Ts, node.scen.steps
        self.d = playout_steps(node.args, default_h, self.Ts)
        auto = node.scen.playout.auto
        # adaptive: the mailbox's window and the age bound are those of the largest h
        self.rx = PlayoutWorker(node.session, rx_key, node.scen.playout.h_max if auto else self.d * self.Ts,
                                expect=expect, Ts=self.Ts, auth=node.auth,
                                ext_len=ext_len)  # the peer half's extras per sample
        if auto:
            self.rx.buf.track_arrivals()
        node.on_close(self.rx.close)
        self.pub = sample_publisher(node.session, tx_key)
        self.tracker = ClockTracker(node.session, node.keys.clock(peer))
        node.on_close(self.tracker.close)
        self.n_done = 0
        self.tr: dict[str, np.ndarray] = {}
        self._cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        self.gc_pauses = GcPauses()

    def run(self, start: Start | None) -> int:
        """Steps 0 .. N-1 (a stop signal or the leader's stop ends them early), then finish(). 4 when
        no start came."""
        if start is None:
            print(f"teleop {self.node.role}: no start message (is the leader running?)", file=sys.stderr)
            return 4
        self.begin(start)
        self.node.loop_gate = self.ticker.gate  # checkpoints are written in the loop's idle time
        prepare_loop(self.Ts)
        self._cpu0 = resource.getrusage(resource.RUSAGE_SELF)  # the run's own CPU, not the design's
        self.gc_pauses.install()
        try:
            for n in range(self.N):
                if self.node.stop.is_set():
                    break
                self.tick(n)
        finally:
            self.node.loop_gate = None  # a checkpoint still being written need not wait for ticks
        try:
            return self.finish()
        finally:
            self.gc_pauses.remove()

    def gc_summary(self) -> dict:
        """The collector's pauses during the loop, their times in seconds after tick 0 (GcPauses)."""
        ticker = getattr(self, "ticker", None)
        return self.gc_pauses.summary(ticker.epoch if ticker is not None else None)

    def begin(self, start: Start) -> None:
        raise NotImplementedError

    def tick(self, n: int) -> None:
        raise NotImplementedError

    def finish(self) -> int:
        raise NotImplementedError

    def status_due(self, n: int, holding: bool) -> bool:
        """Whether tick n publishes the status (and the clock telemetry): every 10 ticks, and while
        holding every tick up to one per 50 ms (every tick at 20 Hz, as before; at 1 kHz a status
        per tick was 1000 messages a second for the router and the peer during a hold)."""
        return n % 10 == 0 or (holding and n % max(1, round(0.05 / self.Ts)) == 0)

    def traces(self) -> dict[str, np.ndarray]:
        """The traces of the steps done (views: rows < n_done no longer change)."""
        return {k: v[:self.n_done] for k, v in self.tr.items()}

    def cpu_s(self) -> float:
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        return (cpu1.ru_utime + cpu1.ru_stime) - (self._cpu0.ru_utime + self._cpu0.ru_stime)


def take_due(worker: PlayoutWorker, n: int, d: int, state: type[S], k: int | None = None,
             retake: bool = False) -> tuple[S | None, float, int]:
    """The peer's sample due at tick n (step k = n - d: played out at the constant delay h = d Ts) as
    the core's typed `state` (core/samples.py: MasterState or SlaveState, read by field name from the
    wire sample), its reconstructed one-way delay (NaN when none), and how many samples came late
    since the last tick. Before k = 1: the zero initial conditions both ends know. None: not there
    at its tick (the supervisor conceals, then holds). The operator's and the slave's loops both take
    their samples here. k: the step to take when an adaptive playout re-times it (default n - d);
    retake: that step was missed at its own tick, take its late copy (PlayoutWorker.retake)."""
    j = n - d if k is None else k
    delay = float("nan")
    phys = state._fields[:4]  # the physics; the controller's extras follow (samples.py)
    if j <= 0:
        return state(0.0, 0.0, 0.0, 0.0, (0.0,) * worker.ext_len), delay, len(worker.drain_late())
    got = worker.retake(j) if retake else worker.take(j)
    if got is None:
        return None, delay, len(worker.drain_late())
    s = got.sample
    return state(*(float(getattr(s, f)) for f in phys), s.ext), got.delay, len(worker.drain_late())


def playout_steps(args: argparse.Namespace, default_h: float, Ts: float) -> int:
    """The constant playout delay in samples: --playout-h, else the scenario's delay."""
    h = args.playout_h if args.playout_h not in (None, "auto") else default_h
    d = round(h / Ts)
    if h < 0 or abs(d * Ts - h) > 1e-9:
        raise ValueError(f"--playout-h {h} must be a non-negative multiple of Ts = {Ts}")
    return d


def publish_start(session: Any, keys: Keys, steps: int, leader: str, lead_s: float = 0.5,
                  clock: Callable[[], float] = time.time, epoch: float | None = None, nonce: bytes = b"",
                  auth: SampleAuth | None = None, d_sm: int | None = None, netctl: str | None = None) -> float:
    """Put the start message: epoch = now + lead_s in the leader's clock, or the given epoch when
    republishing a start already made (late joiners accept an epoch in the past). With auth it is
    sealed (direction "ctl") and carries the run's nonce; d_sm: the operator's playout delay (samples);
    netctl: the role allowed to change the network live (the operator, when it serves the console)."""
    if epoch is None:
        epoch = clock() + lead_s
    msg = {"cmd": "start", "epoch": epoch, "steps": steps, "leader": leader, "nonce": bytes(nonce), "t": clock()}
    if d_sm is not None:
        msg["d_sm"] = int(d_sm)
    if netctl is not None:
        msg["netctl"] = netctl
    session.put(ctl_key(keys), _ctl_bytes(keys, msg, auth))
    return epoch


def publish_stop(session: Any, keys: Keys, leader: str, nonce: bytes, auth: SampleAuth | None = None) -> None:
    """The leader's stop: obeyed by the processes that took its start with this nonce."""
    session.put(ctl_key(keys), _ctl_bytes(keys, {"cmd": "stop", "leader": leader, "nonce": bytes(nonce)}, auth))


def _ctl_bytes(keys: Keys, msg: dict, auth: SampleAuth | None) -> bytes:
    payload = msgpack.packb(msg, use_bin_type=True)
    return auth.bind(keys.name, b"", "ctl").seal(payload) if auth is not None else payload


def _sample_auth(role: str, args: argparse.Namespace) -> SampleAuth | None:
    """The ring that seals and opens this role's samples (None for the channel)."""
    ring = _key_ring(role, args)
    return ring if role in TX_DIRECTION else None


def _key_ring(role: str, args: argparse.Namespace) -> SampleAuth | None:
    """The key ring: --sample-key FILE, else $TELEOP_SAMPLE_KEY; refused at start when neither is
    given without --insecure (the channel needs none: it relays bytes, and uses a ring it is given
    only for the console's live network changes)."""
    insecure = getattr(args, "insecure", False)
    path = getattr(args, "sample_key", None)
    env = SampleAuth.from_env()  # always taken out of the environment
    if insecure:
        if path is not None:
            raise ValueError("--insecure and --sample-key exclude each other: drop one")
        return None
    auth = SampleAuth.from_file(path) if path is not None else env
    if auth is None and role in TX_DIRECTION:
        raise ValueError("no sample key: pass --sample-key FILE (make one with `teleop keygen FILE`, the same "
                         "file on the operator and the slave), or --insecure to run unsealed")
    return auth


def publish_net(session: Any, keys: Keys, start: Start, sender: str, seq: int, k: int, direction: str,
                setting: dict, auth: SampleAuth | None) -> None:
    """A live network change (the console's sliders) on the ctl key: direction's samples of step k
    and later get `setting` at the channel. Sealed with the run's key, bound to its nonce (direction
    "netctl"); seq increases per sender, so a replayed copy is refused."""
    msg = {"cmd": "net", "from": sender, "nonce": bytes(start.nonce), "seq": int(seq), "k": int(k),
           "dir": direction, **setting}
    payload = msgpack.packb(msg, use_bin_type=True)
    session.put(ctl_key(keys), auth.bind(keys.name, start.nonce, "netctl").seal(payload) if auth is not None else payload)


def _tmp_for(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = _tmp_for(path)
    tmp.write_bytes(data)
    os.replace(tmp, path)


class _Yielding:
    """A file wrapper that writes in 64 KiB pieces and lets other threads have the GIL between them.
    np.savez hands the zip stream each array in one write (and into a BytesIO, one more copy), C
    calls that hold the GIL for their whole length: 4-6 ms for a minute of 1 kHz traces, measured
    as the loop thread's wake-up delay; in pieces, under 0.6 ms."""

    PIECE = 1 << 16

    def __init__(self, f: Any, before: Callable[[], None] | None = None) -> None:
        self.f = f
        self.before = before or (lambda: rt_sleep(0))  # a switch point: the GIL goes to a waiting thread

    def write(self, data: Any) -> int:
        mv = memoryview(data).cast("B")
        for i in range(0, len(mv), self.PIECE):
            self.before()
            self.f.write(mv[i:i + self.PIECE])
        return len(mv)

    def flush(self) -> None:
        pass


def _write_npz(path: Path, arrays: dict[str, np.ndarray], before: Callable[[], None] | None = None) -> None:
    """np.savez's format (an uncompressed zip of .npy files, read by np.load), written atomically and
    in pieces that never hold the GIL for long (see _Yielding), `before` called before each."""
    tmp = _tmp_for(path)
    with open(tmp, "wb") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, a in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as w:
                np.lib.format.write_array(_Yielding(w, before), np.asanyarray(a), allow_pickle=False)
    os.replace(tmp, path)


def _jsonable(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


class SubscribedWorker:
    """A subscriber feeding a thread of its own through a condition variable (`_on_sample` and
    `_run` are the subclass's); `close()` undeclares and stops both."""

    def _start(self, session: Any, key: str, name: str) -> None:
        self.cv = threading.Condition()
        self._stop = False
        self.sub = session.declare_subscriber(key, direct(self._on_sample))
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.thread.start()

    def _on_sample(self, sample: Any) -> None:
        raise NotImplementedError

    def _run(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        self.sub.undeclare()
        with self.cv:
            self._stop = True
            self.cv.notify()
        self.thread.join(2.0)


class PlayoutWorker:
    """Subscribes to a sample stream, decodes (counting rejects), type-checks and pushes every
    sample into a step-indexed Mailbox (shared/core/playout.py); the consumer's tick takes k = n - d.
    No thread of its own: the Zenoh callback and take() share one lock, and both stamp their time
    inside it, so "arrived after the tick" and "not there at the take" are the same event."""

    def __init__(self, session: Any, key: str, h: float, expect: type | None = None,
                 clock: Callable[[], float] = time.time, auth: SampleAuth | None = None,
                 Ts: float | None = None, window: int | None = None, ext_len: int = 0):
        self.h = float(h)
        self.expect = expect
        self.ext_len = ext_len  # the controller's extras per sample (controllers/base.py Spec)
        d = round(self.h / Ts) if Ts else 0
        if window is None:  # the d = h / Ts steps in flight, plus the default margin
            window = WINDOW + d
        # a genuine k runs at most d + a few steps ahead of the consumer (it arrives no earlier than
        # it is made); the t_send bounds hold any clock error the estimator handles (+-2.5 s steps)
        ahead = min(window, d + max(AHEAD_MIN, round(AHEAD_S / Ts) if Ts else 0))
        # k = 1: the first sample (sent during tick 0)
        self.buf: Mailbox = Mailbox(window, start=1, ahead=ahead, max_future_s=MAX_FUTURE_S,
                                    max_age_s=self.h + MAX_AGE_S)
        self.decoder = Decoder(auth)
        self.clock = clock
        self.wrong_type = 0
        self.wrong_schema = 0  # a sample whose extras do not fit this run's controller: dropped, counted
        self.recent = RecentCopies(RECENT_COPIES)  # exact copies refused before decoding (_known_copy)
        self.copies_dropped = 0
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, direct(self._on_sample))

    def _on_sample(self, sample: Any) -> None:
        payload = sample.payload.to_bytes()
        with self.lock:
            t_arr = self.clock()
            if self._known_copy(payload, t_arr):
                return
            msg = self.decoder(payload)
            if msg is None:
                err = self.decoder.last_error
                if err is not None and err.reason in DETERMINISTIC_REFUSALS and len(payload) <= RECENT_MAX_BYTES:
                    self.recent.put(payload, err.reason)
                return
            if self.expect is not None and not isinstance(msg, self.expect):
                self.wrong_type += 1
                return
            if len(msg.ext) != self.ext_len:
                self.wrong_schema += 1
                return
            if self.buf.push(msg, t_arr) == ACCEPTED:
                self.recent.put(payload, (msg.k, msg.t_send))

    def _known_copy(self, payload: bytes, t_arr: float) -> bool:
        """Cheap refusals first: an exact copy of recent bytes is counted as what it was the first time
        (a duplicate of an accepted sample, or the same refusal) without decoding or a MAC."""
        seen = self.recent.get(payload) if len(payload) <= RECENT_MAX_BYTES else None
        if seen is None:
            return False
        if isinstance(seen, str):
            self.decoder.count(seen)
            self.copies_dropped += 1
            return True
        if self.buf.push_copy(seen[0], seen[1], t_arr) is None:
            return False
        self.copies_dropped += 1
        return True

    def bind(self, seal: Seal | None) -> None:
        """After the start: open the peer's samples with the run's Seal (a keyed worker refuses
        everything as bad_mac until then; those verdicts are forgotten now)."""
        if seal is not None:
            with self.lock:
                self.decoder.auth = seal
                self.recent = RecentCopies(RECENT_COPIES)

    def take(self, k: int) -> Taken | None:
        """At the consumer's tick for k: the sample with its delay and slack, or None (late or lost)."""
        with self.lock:
            return self.buf.take(k, self.clock())

    def set_clock_offset(self, offset: float) -> None:
        with self.lock:
            self.buf.set_clock_offset(offset)

    def drain_late(self) -> list[Late]:
        with self.lock:
            return self.buf.drain_late()

    def retake(self, k: int) -> Taken | None:
        """A k missed at its tick, from its late copy (Mailbox.retake: an adaptive playout's rewind)."""
        with self.lock:
            return self.buf.retake(k, self.clock())

    def drain_arrivals(self) -> list[float]:
        """The delays of the samples that arrived since the last call (Mailbox.track_arrivals)."""
        with self.lock:
            return self.buf.drain_arrivals()

    def stats(self, defer: bool = False) -> dict:
        with self.lock:
            s = self.buf.stats(defer)
            s["rejected_decode"] = self.decoder.rejected_total
            s["rejected_reasons"] = dict(self.decoder.rejected)
            s["wrong_type"] = self.wrong_type
            s["wrong_schema"] = self.wrong_schema
            s["copies_dropped_early"] = self.copies_dropped  # also in duplicate / rejected_reasons
        s["playout_delay"] = self.h
        return s

    def close(self) -> None:
        self.sub.undeclare()


class ClockTracker:
    """Keeps an offset estimate to a peer's clock queryable, refreshed in the background.
    offset() = peer_clock - local_clock (the estimator's server-minus-client). The lock only guards
    the estimator, never an exchange in flight (a silent peer must not stall the caller).

    Clock steps (docs/liveness-and-clocks.md): when either clock steps, the estimator re-bases on the
    exchanges after the step alone (never a mixture); while exchanges look like a step (`stepping`)
    the tracker probes every FAST_S instead of interval_s, so a step is re-based within about 50 ms
    of the first exchange that sees it, and REFILL more fast exchanges then refill the new window.
    drain_events() -> [{"t_wall", "kind": "clock_step", "peer": key, "step_s" (change of offset()),
    "cause": "local" | "peer", "local_step_s", "suspect_s" (first suspect exchange to re-base), ...}];
    "local" when this process's own wall clock stepped by about -step_s against its monotonic clock."""

    FAST_S = 0.02
    REFILL = 8  # fast exchanges after a re-base

    def __init__(self, session: Any, key: str, clock: Callable[[], float] = time.time,
                 interval_s: float = 0.25, mono: Callable[[], float] = time.monotonic):
        self.client = ClockClient(session, key, clock=clock, timeout_s=0.5, feed=False)  # self.est is fed
        self.est = ClockEstimator()
        self.key = key
        self.clock = clock
        self.mono = mono
        self.interval_s = interval_s
        self._stop = threading.Event()
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, name=f"clock:{key}", daemon=True)
        self._wall = WallWatch()
        self._local_steps: list[tuple[float, float]] = []  # (monotonic time, step) of this wall clock
        self._suspect_since: float | None = None
        self._events: list[dict] = []
        self._fast_left = 0

    def exchange(self) -> bool:
        ex = self.client.exchange()
        self._watch_local()
        if ex is None:
            return False
        with self.lock:
            try:
                self.est.add(*ex)
            except ValueError:  # non-causal: a step of this clock inside the exchange
                return False
            now = self.mono()
            for st in self.est.drain_events():
                self._events.append(self._describe(st, now))
                self._fast_left = self.REFILL  # refill the new window quickly: best round trips sooner
            if self.est.pending and self._suspect_since is None:
                self._suspect_since = now
            elif not self.est.pending:
                self._suspect_since = None
        return True

    def _watch_local(self) -> None:
        diff, unc = wall_minus_monotonic(self.clock, self.mono)
        if unc > 0.001:
            return
        m = self.mono()
        step = self._wall.observe(diff + m, m)
        if step is not None:
            self._local_steps = [(t, s) for t, s in self._local_steps if m - t < 10.0] + [(m, step)]

    def _describe(self, st: dict, now: float) -> dict:
        local = next((s for t, s in reversed(self._local_steps)
                      if now - t < 10.0 and abs(s + st["step_s"]) < 0.05 + 0.05 * abs(s)), None)
        ev = {"t_wall": self.clock(), "kind": "clock_step", "peer": self.key, "step_s": st["step_s"],
              "cause": "local" if local is not None else "peer", "local_step_s": local,
              "suspect_s": now - self._suspect_since if self._suspect_since is not None else 0.0,
              "old_offset": st["old_offset"], "new_offset": st["new_offset"], "bound": st["bound"],
              "n": st["n"]}
        return ev

    def sync(self, n: int = 16) -> bool:
        ok = 0
        for _ in range(n):
            ok += self.exchange()
            rt_sleep(0.01)
        return ok > 0

    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.FAST_S if self.est.pending or self._fast_left else self.interval_s):
            self._fast_left = max(self._fast_left - 1, 0)
            with contextlib.suppress(Exception):  # the session is closing; the next round tells
                self.exchange()

    def has_estimate(self) -> bool:
        with self.lock:
            return self.est.ready

    @property
    def stepping(self) -> bool:
        """Exchanges disagree with the estimate (a step being confirmed): offset() is the old one."""
        with self.lock:
            return self.est.pending > 0

    def offset(self) -> float:
        with self.lock:
            return float(self.est.offset_at(self.clock()))

    def drain_events(self) -> list[dict]:
        with self.lock:
            ev, self._events = self._events, []
            return ev

    def snapshot(self) -> dict:
        with self.lock:
            s = self.est.snapshot(self.clock())
        s["steps_detected"] = s["n_steps"]
        return s

    def close(self) -> None:
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join(2.0)
