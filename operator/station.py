"""`teleop operator`: the operator station. Simulates the master device (1) under the operator
force profile, feels F_e played out at constant h, publishes master samples at Ts."""

from __future__ import annotations

import argparse
import resource
import sys
import time

import msgpack
import numpy as np
from teleop.shared.node import (
    ClockTracker,
    Node,
    PlayoutWorker,
    add_common_args,
    playout_steps,
    run_role,
    sample_publisher,
)
from teleop.shared.protocol import MasterSample, SlaveSample, encode
from teleop.shared.rt import Ticker
from teleop.shared.sim import MasterStation
from teleop.shared.supervisor import HOLD, STATE_CODE, OperatorSide


class PeerEstimate:
    """The slave's own estimate of (operator - slave), from its status messages. The pair is one
    attribute, replaced whole by the subscriber's thread: the loop never reads an offset with the
    bound of another message. Unreadable status messages are counted, not raised."""

    def __init__(self) -> None:
        self.pair: tuple[float | None, float] = (None, float("inf"))
        self.bad = 0

    @property
    def offset(self) -> float | None:
        return self.pair[0]

    @property
    def bound(self) -> float:
        return self.pair[1]

    def on_status(self, sample: object) -> None:
        try:
            m = msgpack.unpackb(sample.payload.to_bytes())  # type: ignore[attr-defined]
            if m.get("clock_offset") is not None and m.get("clock_bound") is not None:
                self.pair = (float(m["clock_offset"]), float(m["clock_bound"]))
        except Exception:  # noqa: BLE001 - a peer's status is advisory; counted in the result
            self.bad += 1


def best_offset(tracker: ClockTracker, peer: PeerEstimate) -> float:
    """operator - slave from whichever side has the tighter bound (both estimate the same pair of
    clocks; a busy or instrumented process sees longer round trips)."""
    own = tracker.snapshot()
    # status is unsealed: a peer estimate is used only when its interval meets ours (both hold the
    # true offset when genuine), so a forged status cannot move the offset beyond our own bound
    offset, bound = peer.pair
    if offset is not None and bound < own["bound"] and abs(offset + own["offset"]) <= bound + own["bound"]:
        return offset
    return -own["offset"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_args(p, "operator")


def run(args: argparse.Namespace) -> int:
    return run_role("operator", args, _run)


def _run(node: Node) -> int:
    args, scen, keys = node.args, node.scen, node.keys
    node.install_signals()
    Ts, N = scen.Ts, scen.steps
    d = playout_steps(args, scen.delay_sm, Ts)
    fb = PlayoutWorker(node.session, keys.sm_rx, d * Ts, expect=SlaveSample, Ts=Ts, auth=node.auth)
    node.on_close(fb.close)
    pub = sample_publisher(node.session, keys.ms_tx)
    tracker = ClockTracker(node.session, keys.clock("slave"))
    node.on_close(tracker.close)
    peer_est = PeerEstimate()
    peer_sub = node.session.declare_subscriber(keys.status("slave"), peer_est.on_status)
    node.on_close(peer_sub.undeclare)
    node.open_telemetry()
    node.start_d_sm = d  # when leading: the slave conceals with the playout delay actually used here
    # leading: sync to the slave's clock while everything is idle, before the start
    start = node.wait_start(peers=["slave"] + ([] if args.direct else ["channel"]),
                            before_start=lambda: tracker.sync(16))
    if start is None:
        print("teleop operator: no start message (is the leader running?)", file=sys.stderr)
        return 4
    N = min(N, start.steps)
    fb.bind(node.opener("sm"))  # sealed runs: the slave's samples of this run only
    tracker.sync(4)
    tracker.start()
    snap = tracker.snapshot()
    node.journal_start(f"{N} steps of {Ts * 1e3:g} ms, h = {d * Ts:.3f} s (d = {d}) toward the operator, clock offset "
                       f"slave - operator {snap['offset'] * 1e3:+.2f} ms (bound {snap['bound'] * 1e3:.2f} ms)")
    master = MasterStation(scen.plant, Ts)
    side = OperatorSide(scen.model, Ts, scen.supervisor)  # conceal, then fade the felt force, as in teleop sim
    F = scen.force(np.arange(N) * Ts)
    tr = {k: np.full(N, np.nan) for k in ("x_m", "v_m", "F_h", "F_e_felt", "sm_delay", "concealed", "state",
                                          "felt_gain")}
    ticker = Ticker(start.epoch, Ts)
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    n_done = 0
    logged_events = 0
    own_offset_until = -1  # after a clock step, trust only our own estimate for a while
    peers = ("slave",) if args.direct else ("slave", "channel")

    def result() -> dict:  # the final write's and every checkpoint's
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        sup = side.summary()
        return {"role": "operator", "steps": n_done, "h_s": d * Ts, "d": d, "epoch": start.epoch,
                "sent": n_done, "timing": ticker.stats.summary(), "feedback": fb.stats(),
                "concealed": side.sup.concealed, "clock": tracker.snapshot(),
                "clock_used": {"offset_operator_minus_slave": best_offset(tracker, peer_est),
                               "slave_bound": peer_est.bound, "slave_status_unreadable": peer_est.bad},
                "supervisor": {k: v for k, v in sup.items() if k != "events"}, "events": sup["events"],
                "force": scen.force.name, "realtime": getattr(node, "realtime", None),
                "peers": node.liveness.snapshot(),
                "ctl_rejected": dict(node.ctl_rejected),
                "cpu_s": (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)}

    def traces() -> dict:
        return {k: v[:n_done] for k, v in tr.items()}

    for n in range(N):
        if node.stop.is_set():
            break
        ticker.wait(n)
        for ev in ticker.drain_events():  # this host's wall clock stepped; ticks are on CLOCK_MONOTONIC
            node.event("wall_clock_step", f"{ev['step_s']:+.3f} s", n=n)
        for ev in tracker.drain_events():  # the offset re-based after a step of either clock
            node.event("clock_step", f"{ev['step_s']:+.3f} s ({ev['cause']} clock)", n=n)
            own_offset_until = n + round(2.0 / Ts)  # the slave's published estimate is stale now
            fb.set_clock_offset(-tracker.offset())
        for ev in node.liveness.drain_events():  # peer_seen / peer_lost / peer_back
            if ev["kind"] != "peer_seen":
                node.event(ev["kind"], ev["role"], n=n)
        if n % 10 == 0 and tracker.has_estimate():
            off = -tracker.offset() if n < own_offset_until or tracker.stepping else best_offset(tracker, peer_est)
            fb.set_clock_offset(off)  # receiver - sender
        j = n - d
        delay = np.nan
        if j <= 0:
            vec = np.zeros(4)  # zero initial conditions: nothing was felt before the start
        else:
            got = fb.take(j)
            s = got.sample if got is not None else None
            vec = None
            if s is not None:
                vec = np.array([s.x_s, s.v_s, s.F_e, s.u_s])
                delay = got.delay
        late = len(fb.drain_late())
        alive = [node.liveness.alive(r) for r in peers]
        out = side.tick(n, vec, peer_alive=False if any(a is False for a in alive) else None, late=late)
        F_ef = out.F_e_felt
        tr["x_m"][n], tr["v_m"][n] = master.X
        tr["F_h"][n], tr["F_e_felt"][n] = F[n], F_ef
        new = master.step(float(F[n]), F_ef)
        pub.put(node.seal(encode(MasterSample(seq=n + 1, k=n + 1, t_send=time.time(), x_m=float(new[0]),
                                              v_m=float(new[1]), F_h=float(F[n]), F_e_felt=F_ef))))
        ticker.done()
        tr["sm_delay"][n], tr["concealed"][n] = delay, float(out.concealed)
        tr["state"][n], tr["felt_gain"][n] = STATE_CODE[out.state], out.gain
        st = fb.buf
        node.log(n, {"x_m": tr["x_m"][n], "F_h": F[n], "F_e_felt": F_ef,  # telemetry.FIELDS["operator"]
                     "sm_delay": delay, "sm_depth": st.depth, "sm_late": st.late, "sm_lost": st.lost,
                     "sm_duplicates": st.duplicate, "sm_rejected": fb.decoder.rejected_total,
                     "state": tr["state"][n], "felt_gain": out.gain,
                     "period_error_ms": ticker.stats.last_error * 1e3, "missed": ticker.stats.missed})
        logged_events = node.report_events(side.sup.events, logged_events)
        if n % 10 == 0 or out.state == HOLD:
            node.publish_status(state="running", n=n, x_m=float(tr["x_m"][n]), late=st.late, lost=st.lost,
                                delay=None if np.isnan(delay) else float(delay), supervisor=out.state,
                                felt_gain=out.gain)
        n_done = n + 1
        node.checkpoint(n_done, result, traces)  # a kill -9 loses at most the last second
    node.publish_status(state="done", n=n_done)
    node.write_result(result(), traces())
    st = fb.buf
    felt = tr["F_e_felt"][:n_done]
    node.journal_end(f"{n_done} of {N} steps, {n_done} master samples sent; slave samples played out "
                     f"{st.taken_ok}, late {st.late}, lost {st.lost}, concealed {side.sup.concealed}; max |F_e felt| "
                     f"{float(np.max(np.abs(felt))) if n_done else 0.0:.2f} N; missed deadlines {ticker.stats.missed}")
    return 0 if n_done == N else 130
