"""`teleop channel`: network emulation between operator and slave. Forwards each direction with
its own seeded impairments; the delay is applied from the sender's timestamp."""

from __future__ import annotations

import argparse
import heapq
import math
import resource
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

from ..shared.core.auth import AuthError
from ..shared.core.impairments import Impairment, ImpairmentConfig, NetSetting, load_channel_config
from ..shared.core.playout import MAX_FUTURE_S, FirstByK, Stats
from ..shared.core.protocol import Decoder
from ..shared.runtime.node import (
    ClockTracker,
    Node,
    Start,
    SubscribedWorker,
    add_common_args,
    run_role,
    sample_publisher,
)
from ..shared.runtime.rt import GcPauses, SenderToMonotonic, prepare_loop, wall_minus_monotonic


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_args(p, "channel")
    p.add_argument("--channel-config", type=Path, default=None, metavar="FILE.toml",
                   help="impairments: tables [ms] and [sm] (docs/channel.md); default: constant delays "
                        "equal to the scenario's")
    p.add_argument("--seed", type=int, default=1, help="seed of the impairment random streams")


class Direction(SubscribedWorker):
    """One direction: subscribe to tx, impair, schedule, put on rx.

    Memory is bounded for runs of any length: the per-step records (applied delay by k, dropped and
    duplicated k) keep the most recent RECENT entries, `errors` the most recent ERRORS_KEEP to
    2 * ERRORS_KEEP forward errors (a list, so callers can slice it), and the forward-error
    statistics are streamed (exact n/mean/min/max, median and p99 over a recent window).

    Bounded under floods (the channel has no key: it cannot tell a forgery from a sample): the copies
    waiting for their release are a heap keyed by release time, popped in order, never rescanned; a
    sample is refused in O(1) before it draws anything from the impairment streams when its t_send
    (in channel time) is more than MAX_FUTURE_S ahead (`future_t_send`) or the heap holds `cap`
    copies (`pending_full`); both are counted in `rejected_reasons`.

    Channel time is this host's monotonic clock: the samples keep their senders' wall-clock stamps,
    and the impairments map t_send into monotonic time with `SenderToMonotonic` (the tracker's wall
    offset minus this host's wall - monotonic), so every release is scheduled, waited for and measured
    on the monotonic clock, and a step of this host's wall clock neither bursts nor stalls the
    forwards (docs/liveness-and-clocks.md)."""

    RECENT = 100_000
    ERRORS_KEEP = 1000
    CAP_MIN = 4096

    def __init__(self, node: Node, name: str, src: str, dst: str, cfg: ImpairmentConfig, seed: int,
                 sender: str):
        self.Ts = node.scen.Ts  # nominal send time of sample k: t0 + (k - 1) Ts (outage windows)
        self.name = name
        self.imp = Impairment(cfg, seed)
        self.decoder = Decoder()
        self.heap: list[tuple[float, int, bytes, int, float]] = []
        # 8 x the copies a constant delay keeps in flight (duplicates, jitter), at least CAP_MIN
        self.cap = max(self.CAP_MIN, 8 * math.ceil((cfg.delay_s + cfg.duplicate.extra_delay_s + 1.0) / self.Ts))
        self.refused: dict[str, int] = {"future_t_send": 0, "pending_full": 0}
        self.pending_max = 0
        self.max_k = 0  # the highest step received: a live change must name a later one
        self.applied_by_k = FirstByK(self.RECENT)  # the delay of the first forward of each k, recent
        self._n = 0
        self.errors: list[float] = []  # forward time - scheduled time, recent
        self.forward_error = Stats()
        self.dropped_k: deque[int] = deque(maxlen=self.RECENT)
        self.duplicated_k: deque[int] = deque(maxlen=self.RECENT)
        self.tracker = ClockTracker(node.session, node.keys.clock(sender))
        self.to_mono = SenderToMonotonic()
        # until the tracker has an estimate: the sender's wall clock taken as this host's (offset 0, as before)
        self.imp.set_clock_offset(-wall_minus_monotonic()[0])
        self.pub = sample_publisher(node.session, dst)
        self._start(node.session, src, f"channel:{name}")

    def _on_sample(self, sample: Any) -> None:
        t_arr = time.monotonic()
        payload = sample.payload.to_bytes()
        msg = self.decoder(payload)
        if msg is None:
            return  # counted; a malformed sample is not relayed
        with self.cv:
            if msg.t_send + self.imp.offset - t_arr > MAX_FUTURE_S:
                self.refused["future_t_send"] += 1
                return
            if len(self.heap) >= self.cap:
                self.refused["pending_full"] += 1
                return
            self.max_k = max(self.max_k, msg.k)
            times = self.imp.process(msg.seq, msg.t_send, t_arr, self.imp.t0 + (msg.k - 1) * self.Ts, k=msg.k)
            if not times:
                self.dropped_k.append(msg.k)
            elif len(times) > 1:
                self.duplicated_k.append(msg.k)
            top = self.heap[0][0] if self.heap else math.inf
            for t in times:
                self._n += 1
                heapq.heappush(self.heap, (t, self._n, payload, msg.k, msg.t_send + self.imp.offset))
            self.pending_max = max(self.pending_max, len(self.heap))
            if times and min(times) < top:
                # the forwarding thread sleeps until the earliest release: wake it only when that
                # moved earlier (with a constant delay, never: 1000 needless wake-ups a second at 1 kHz)
                self.cv.notify()

    def _run(self) -> None:
        while True:
            with self.cv:
                while not self._stop and not (self.heap and self.heap[0][0] <= time.monotonic()):
                    timeout = min(self.heap[0][0] - time.monotonic(), 0.5) if self.heap else 0.5
                    self.cv.wait(max(timeout, 0.0))
                if self._stop:
                    return
                t, _, payload, k, t_send_local = heapq.heappop(self.heap)
                now = time.monotonic()
                self._record(k, now - t, now - t_send_local)
            # a put can block (congestion control BLOCK): never with the lock the callback needs
            self.pub.put(payload)

    def _record(self, k: int, error: float, applied: float) -> None:
        self.errors.append(error)
        if len(self.errors) > 2 * self.ERRORS_KEEP:
            del self.errors[: -self.ERRORS_KEEP]
        self.forward_error.add(error * 1e3)
        self.applied_by_k.put_first(k, applied)  # the delay actually applied, first copy of k

    def update_offset(self) -> None:
        if self.tracker.has_estimate():
            d, _ = wall_minus_monotonic()
            # channel monotonic - sender wall: the tracker's channel wall - sender wall, minus d
            off = self.to_mono.update(-self.tracker.offset(), d, time.monotonic())
            with self.cv:
                self.imp.set_clock_offset(off)

    def stats(self, per_k: bool = True, defer: bool = False) -> dict:
        """Counts and statistics; with per_k the per-step records too (dropped, duplicated and
        applied delay by k: up to RECENT entries each, 15-25 ms to build at 1 kHz). Checkpoints
        leave them out (the final result has them), and they are built outside the lock the
        callback needs: a 25 ms hold there made a burst of late samples every second at 1 kHz."""
        with self.cv:
            s = self.imp.stats(defer)
            reasons = self.decoder.reasons() | {k: v for k, v in self.refused.items() if v}
            s["rejected"] = sum(reasons.values())
            s["rejected_reasons"] = reasons
            s["pending"] = len(self.heap)
            s["pending_max"] = self.pending_max
            s["pending_cap"] = self.cap
            s["local_clock_steps_held"] = self.to_mono.holds
            if per_k:
                dropped, duplicated = list(self.dropped_k), list(self.duplicated_k)
                applied = self.applied_by_k.items()  # sorted by k
            s["forward_error_ms"] = self.forward_error.summary(defer)
        if per_k:
            s["dropped_k"], s["duplicated_k"] = dropped, duplicated
            s["applied_delay_by_k"] = {str(k): v for k, v in applied}
        s["clock"] = self.tracker.snapshot()
        return s

    def close(self) -> None:
        super().close()
        self.tracker.close()


class NetControl:
    """The console's live network changes (a "net" control message, docs/console.md): accepted only
    from the role the run's start names (`netctl`), for this run's nonce, with an increasing seq, for a
    step this direction has not reached yet; sealed runs need the channel to hold the key ring. An
    accepted change is scheduled in the direction's Impairment from step k on (so the offline replay
    applies it at the same sample), recorded in the result's "changes" and as an event."""

    def __init__(self, node: Node, dirs: dict[str, Direction], cfg: dict[str, ImpairmentConfig]):
        self.node, self.dirs = node, dirs
        self.current = dict(cfg)
        self.last_seq = -1
        self.changes: list[dict] = []

    def on_msg(self, raw: bytes, msg: dict) -> str | None:
        node, st = self.node, self.node.run_start
        if st is None or msg.get("nonce", b"") != st.nonce:
            return "not_this_run"
        if st.netctl is None or msg.get("from") != st.netctl:
            return "net_not_allowed"
        if st.sealed:
            if node.key_ring is None:
                return "unverifiable"
            try:
                node.key_ring.bind(node.keys.name, st.nonce, "netctl").open(raw)
            except AuthError as e:
                return e.reason
        seq, k, name = msg.get("seq"), msg.get("k"), msg.get("dir")
        if type(seq) is not int or type(k) is not int or name not in self.dirs:
            return "bad_net"
        if seq <= self.last_seq:
            return "replayed"
        d = self.dirs[name]
        try:
            new = NetSetting.from_msg(msg).apply(self.current[name])
        except ValueError:
            return "bad_net"
        with d.cv:
            if k <= d.max_k:
                return "past_step"
            d.imp.schedule(k, new)
        self.last_seq, self.current[name] = seq, new
        said = NetSetting.of(new)
        self.changes.append({"dir": name, "k": k, "setting": said.to_dict(), "config": new.to_dict()})
        node.event("net_change", f"{name}: delay {said.delay_s:g} s, jitter +/-{said.jitter_s:g} s, loss "
                                 f"{said.loss:g} from step {k} (asked by the {st.netctl})", n=k)
        return None


def run(args: argparse.Namespace) -> int:
    return run_role("channel", args, _run)


def _run(node: Node) -> int:
    args, scen = node.args, node.scen
    cfg = load_channel_config(args.channel_config, *scen.channel_delays)
    node.install_signals()
    dirs = _directions(node, cfg)
    net = NetControl(node, dirs, cfg)
    node.on_net_ctl = net.on_msg
    start = node.wait_start()
    if start is None:
        print("teleop channel: no start message (is the leader running?)", file=sys.stderr)
        return 4
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    epoch_local = _join(start, dirs)
    prepare_loop(scen.Ts)
    gc_pauses = GcPauses(stamp=time.time).install()  # timed on the monotonic clock, stamped after epoch_local
    steps = min(scen.steps, start.steps)
    max_delay = max(c.delay_s for c in cfg.values()) + 1.0
    # the end and the outage windows follow from the epoch, so a channel started after it (restarted,
    # or by hand) rejoins the running session: the leader republishes the start every 0.5 s
    # the loop below runs on the monotonic clock (a wall step here must not end or stretch the run)
    epoch_mono = epoch_local - wall_minus_monotonic()[0]
    end = epoch_mono + steps * scen.Ts + max_delay + 0.5
    sender = {"ms": "operator", "sm": "slave"}
    node.journal_start(", ".join(f"{k}: delay {c.delay_s * 1e3:g} ms, clock offset {dirs[k].tracker.offset() * 1e3:+.2f} ms "
                                 f"to the {sender[k]}" for k, c in cfg.items()))
    node.open_telemetry()  # before the joined_late event, which it carries
    late_s = time.time() - epoch_local
    if late_s > 0.1:
        node.event("joined_late", f"instance {args.instance} joined {late_s:.2f} s after the start",
                   n=max(0, int(late_s / scen.Ts)))

    def result(per_k: bool = True, defer: bool = False) -> dict:
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        return {"role": "channel", "instance": args.instance, "joined_late_s": max(0.0, late_s),
                "config": {k: c.to_dict() for k, c in cfg.items()}, "seed": args.seed, "changes": list(net.changes),
                "directions": {k: d.stats(per_k, defer) for k, d in dirs.items()}, "realtime": node.realtime,
                "cpu_s": (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime),
                "gc": gc_pauses.summary(epoch_local)}

    while not node.stop.wait(0.25) and time.monotonic() < end:
        for d in dirs.values():
            d.update_offset()
        n = int((time.monotonic() - epoch_mono) / scen.Ts)
        if 0 <= n < steps:  # after the last step only the in-flight samples are forwarded
            node.log(n, _telemetry(dirs))
        node.publish_status(state="running", **{f"{k}_forwarded": d.imp.forwarded for k, d in dirs.items()})
        node.checkpoint(max(n, 0), lambda defer: result(per_k=False, defer=defer))
    node.write_result(result())
    node.publish_status(state="done")
    node.journal_end(_counts_said(dirs))
    return 0


def _directions(node: Node, cfg: dict[str, ImpairmentConfig]) -> dict[str, Direction]:
    """Both directions, closed with the node, their peer clocks synchronised once before the start."""
    args, keys = node.args, node.keys
    dirs = {
        "ms": Direction(node, "ms", keys.ms_tx, keys.ms_rx, cfg["ms"], args.seed, "operator"),
        "sm": Direction(node, "sm", keys.sm_tx, keys.sm_rx, cfg["sm"], args.seed + 1, "slave"),
    }
    for d in dirs.values():
        node.on_close(d.close)
    for d in dirs.values():
        d.tracker.sync(4)
    return dirs


def _join(start: Start, dirs: dict[str, Direction]) -> float:
    """Synchronise the clocks again, start tracking them and place the outage windows; the epoch in
    the local clock."""
    for d in dirs.values():
        d.tracker.sync(4)
        d.update_offset()
        d.tracker.start()
    # outage windows are in each sender's clock; the epoch is in the operator's (or the local one)
    if start.leader == "operator":
        epoch_local = start.epoch - dirs["ms"].tracker.offset()
    else:
        epoch_local = start.epoch
    dirs["ms"].imp.set_start_time(epoch_local + dirs["ms"].tracker.offset())
    dirs["sm"].imp.set_start_time(epoch_local + dirs["sm"].tracker.offset())
    return epoch_local


def _telemetry(dirs: dict[str, Direction]) -> dict[str, float]:
    vals: dict[str, float] = {}  # telemetry.FIELDS["channel"]
    errs: list[float] = []
    for k, d in dirs.items():
        with d.cv:
            vals[f"{k}_dropped"] = d.imp.dropped_loss + d.imp.dropped_outage
            vals[f"{k}_duplicated"] = d.imp.duplicated
            errs += d.errors[-20:]
    # the channel's timing: how late it forwarded relative to the emulated release instant
    if errs:
        vals["forward_error_ms"] = 1e3 * max(errs)
    return vals


def _counts_said(dirs: dict[str, Direction]) -> str:
    said = []
    for k, d in dirs.items():
        with d.cv:
            s = d.imp.stats()
        said.append(f"{k}: received {s['received']}, forwarded {s['forwarded']}, dropped "
                    f"{s['dropped_loss'] + s['dropped_outage']}, duplicated {s['duplicated']}")
    return "; ".join(said)
