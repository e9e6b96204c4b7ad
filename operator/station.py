"""`teleop operator`: the operator station. Simulates the master device (1) under the operator
force profile, feels F_e played out at constant h, publishes master samples at Ts."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ..shared.core import human
from ..shared.core.protocol import MasterSample, SlaveSample, encode
from ..shared.core.samples import SlaveState
from ..shared.core.sim import MasterStation, controller_spec, make_operator_side
from ..shared.core.supervisor import HOLD, STATE_CODE, OperatorTick
from ..shared.runtime.node import ClockTracker, Node, RoleRun, Start, add_common_args, run_role, take_due
from ..shared.runtime.rt import Ticker
from ..shared.runtime.status import StatusReader
from .console import StationConsole


class PeerEstimate:
    """The slave's own estimate of (operator - slave), from its status messages. The pair is one
    attribute, replaced whole by the subscriber's thread: the loop never reads an offset with the
    bound of another message. Unreadable status messages are counted, not raised; in a sealed run
    only the slave's sealed status is read (`reader`: a forged estimate is refused and counted)."""

    def __init__(self, reader: StatusReader | None = None) -> None:
        self.pair: tuple[float | None, float] = (None, float("inf"))
        self.bad = 0
        self.reader = reader or StatusReader(None, "")

    @property
    def offset(self) -> float | None:
        return self.pair[0]

    @property
    def bound(self) -> float:
        return self.pair[1]

    def on_status(self, sample: object) -> None:
        m = self.reader.read(sample)
        if m is None:
            self.bad += 1
            return
        try:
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


def _open_console(op: OperatorRun) -> StationConsole:
    return StationConsole(op)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_args(p, "operator")
    g = p.add_argument_group("console (a person drives the master from a browser; docs/console.md)")
    g.add_argument("--console", action="store_true", help="serve the console page; F_h comes from the person's hand")
    g.add_argument("--console-bind", default="127.0.0.1", metavar="ADDR",
                   help="address of the console page (default 127.0.0.1; another needs TLS and a token)")
    g.add_argument("--console-port", type=int, default=8770, metavar="PORT", help="its port (0: any free one)")
    g.add_argument("--console-cert", type=Path, default=None, metavar="PEM", help="TLS certificate of the page")
    g.add_argument("--console-key", type=Path, default=None, metavar="PEM", help="... and its private key")
    g.add_argument("--viewer-url", default=None, metavar="URL", help="the live Rerun web viewer the page links to")
    g.add_argument("--channel-config", type=Path, default=None, metavar="FILE.toml",
                   help="the channel's impairments: the console's sliders start from them")


def run(args: argparse.Namespace) -> int:
    return run_role("operator", args, _run)


def _run(node: Node) -> int:
    op = OperatorRun(node)
    return op.run(op.wait())


class OperatorRun(RoleRun):
    """One run of the operator station: the master device (1) under F_h, the slave's samples played
    out at constant h, the supervisor's felt force, a master sample sent each tick."""


    def __init__(self, node: Node) -> None:
        args, keys = node.args, node.keys
        super().__init__(node, keys.sm_rx, SlaveSample, keys.ms_tx, "slave", node.scen.playout_d("sm") * node.scen.Ts,
                         ext_len=len(controller_spec(node.scen).sm_ext))
        self.ad = None  # [playout] h = "auto": adaptive_rt.AdaptiveEnd, from the start
        self.peer_est = PeerEstimate(StatusReader(node.auth, keys.name))
        peer_sub = node.session.declare_subscriber(keys.status("slave"), self.peer_est.on_status)
        node.on_close(peer_sub.undeclare)
        node.open_telemetry()
        node.start_d_sm = self.d  # when leading: the slave conceals with the playout delay actually used here
        self.peers = ("slave",) if args.direct else ("slave", "channel")
        self.console = _open_console(self) if args.console else None
        if self.console is not None and not args.direct:
            node.start_netctl = "operator"  # leading: this console may change the network live
        self.stopped_by_person = False

    def wait(self) -> Start | None:
        # leading: sync to the slave's clock while everything is idle, before the start
        return self.node.wait_start(peers=list(self.peers), before_start=lambda: self.tracker.sync(16))

    def begin(self, start: Start) -> None:
        node, scen, Ts, d = self.node, self.node.scen, self.Ts, self.d
        self.start = start
        self.N = N = min(self.N, start.steps)
        self.rx.bind(node.opener("sm"))  # sealed runs: the slave's samples of this run only
        self.tracker.sync(4)
        self.tracker.start()
        snap = self.tracker.snapshot()
        node.journal_start(f"{N} steps of {Ts * 1e3:g} ms, h = {d * Ts:.3f} s (d = {d}) toward the operator, clock "
                           f"offset slave - operator {snap['offset'] * 1e3:+.2f} ms (bound {snap['bound'] * 1e3:.2f} ms)")
        self.master = MasterStation(scen.plant, Ts)
        if scen.playout.auto:
            from ..shared.runtime.adaptive_rt import AdaptiveEnd

            self.ad = AdaptiveEnd(node, self.rx, d, scen.playout_d("ms"))
        self.side = make_operator_side(scen)  # the controller's operator half; conceal, then fade, as teleop sim
        # the person's hand through the console, or the force profile, or the arm on an intended motion
        self.human = self.console.hand if self.console is not None else human.make(scen, np.arange(N) * Ts)
        self.tr = {k: np.full(N, np.nan) for k in ("x_m", "v_m", "F_h", "F_e_felt", "sm_delay", "concealed", "state",
                                                   "felt_gain", "period_error_ms", "x_int")
                   + (("hand",) if self.console is not None else ())}
        self.ticker = Ticker(start.epoch, Ts)
        self.logged_events = 0
        self.own_offset_until = -1  # after a clock step, trust only our own estimate for a while

    def tick(self, n: int) -> None:
        node, rx, tracker, tr, Ts = self.node, self.rx, self.tracker, self.tr, self.Ts
        self.ticker.wait(n)
        if node.tick_events(n, self.ticker, tracker):  # the offset re-based after a step of either clock
            self.own_offset_until = n + round(2.0 / Ts)  # the slave's published estimate is stale now
            rx.set_clock_offset(-tracker.offset())
        if n % 10 == 0 and tracker.has_estimate():
            stale = n < self.own_offset_until or tracker.stepping
            rx.set_clock_offset(-tracker.offset() if stale else best_offset(tracker, self.peer_est))  # rx - tx
        repeat = False
        if self.ad is None:
            vec, delay, late = take_due(rx, n, self.d, SlaveState)
        else:
            vec, delay, late, repeat = self.ad.take(n, SlaveState)  # a repeat hands the last sample again
            self.side.sup.events.extend(self.ad.events)
            self.ad.events.clear()
        X_m = self.master.X
        F_h = self.human.force(n, X_m)  # from X_m(n) alone: known before the felt force, as offline
        out = self.side.tick(n, vec, peer_alive=node.peer_alive(self.peers), late=late, X_m=X_m, F_h=F_h,
                             repeat=repeat)
        F_ef = out.F_e_felt
        tr["x_m"][n], tr["v_m"][n] = X_m
        tr["F_h"][n], tr["F_e_felt"][n], tr["x_int"][n] = F_h, F_ef, self.human.intended(n)
        self.master.step(F_h, F_ef)
        if self.console is not None:
            self.console.after_tick(n, vec, out.state)
        ms = self.side.sample_out(self.master.X, F_h, F_ef)  # the physics and the controller's extras
        self.pub.put(node.seal(encode(MasterSample(seq=n + 1, k=n + 1, t_send=time.time(), x_m=ms.x_m, v_m=ms.v_m,
                                                   F_h=F_h, F_e_felt=F_ef, ext=ms.ext))))
        self.ticker.done()
        tr["sm_delay"][n], tr["concealed"][n] = delay, float(out.concealed)
        tr["state"][n], tr["felt_gain"][n] = STATE_CODE[out.state], out.gain
        tr["period_error_ms"][n] = self.ticker.stats.last_error * 1e3  # per tick, as the slave's
        self._report(n, out, delay)
        self.n_done = n + 1
        node.checkpoint(self.n_done, self.result, self.traces)  # a kill -9 loses at most the last second

    def _report(self, n: int, out: OperatorTick, delay: float) -> None:
        """Telemetry for the monitor, the supervisor's events, the status message."""
        node, st, tr = self.node, self.rx.buf, self.tr
        node.log(n, {"x_m": tr["x_m"][n], "F_h": tr["F_h"][n], "F_e_felt": out.F_e_felt,  # telemetry.FIELDS
                     "sm_delay": delay, "sm_depth": st.depth, "sm_late": st.late, "sm_lost": st.lost,
                     "sm_duplicates": st.duplicate, "sm_rejected": self.rx.decoder.rejected_total,
                     "state": tr["state"][n], "felt_gain": out.gain,
                     "period_error_ms": self.ticker.stats.last_error * 1e3, "missed": self.ticker.stats.missed})
        self.logged_events = node.report_events(self.side.sup.events, self.logged_events)
        if self.status_due(n, out.state == HOLD):
            node.publish_status(state="running", n=n, x_m=float(tr["x_m"][n]), late=st.late, lost=st.lost,
                                delay=None if np.isnan(delay) else float(delay), supervisor=out.state,
                                felt_gain=out.gain)

    def result(self, defer: bool = False) -> dict:  # the final write's and every checkpoint's (defer)
        node, tracker, peer_est = self.node, self.tracker, self.peer_est
        sup = self.side.summary()
        return {"role": "operator", "controller": node.scen.controller, "steps": self.n_done, "h_s": self.d * self.Ts, "d": self.d,
                "epoch": self.start.epoch, "sent": self.n_done, "timing": self.ticker.stats.summary(defer),
                "feedback": self.rx.stats(defer), "concealed": self.side.sup.concealed, "clock": tracker.snapshot(),
                "clock_used": {"offset_operator_minus_slave": best_offset(tracker, peer_est),
                               "slave_bound": peer_est.bound, "slave_status_unreadable": peer_est.bad,
                               "slave_status_refused": peer_est.reader.counts()},
                "supervisor": {k: v for k, v in sup.items() if k != "events"}, "events": sup["events"],
                "force": node.scen.force.name,
                "operator_model": "console" if self.console is not None else node.scen.operator.model,
                "motion": node.scen.operator.motion if node.scen.operator.model == "arm" else None, "realtime": getattr(node, "realtime", None),
                "peers": node.liveness.snapshot(), "ctl_rejected": dict(node.ctl_rejected),
                "status_unreadable": node.status_unreadable, "status_refused": node.status_reader.counts(),
                "cpu_s": self.cpu_s(), "gc": self.gc_summary(),
                "console": None if self.console is None else self.console.summary(),
                "stopped_by_person": self.stopped_by_person,
                "adaptive": self.ad.summary() if self.ad is not None else None}

    def finish(self) -> int:
        node, n_done, st = self.node, self.n_done, self.rx.buf
        node.publish_status(state="done", n=n_done)
        node.write_result(self.result(), self.traces())
        felt = self.tr["F_e_felt"][:n_done]
        node.journal_end(f"{n_done} of {self.N} steps, {n_done} master samples sent; slave samples played out "
                         f"{st.taken_ok}, late {st.late}, lost {st.lost}, concealed {self.side.sup.concealed}; max "
                         f"|F_e felt| {float(np.max(np.abs(felt))) if n_done else 0.0:.2f} N; missed deadlines "
                         f"{self.ticker.stats.missed}")
        if self.console is not None:
            self.console.close()
        return 0 if n_done == self.N or self.stopped_by_person else 130
