"""`teleop slave`: the remote robot. Plays master samples out at a constant delay h, runs the
slave half of the run's controller (shared/core/controllers: the DGPC by default) at Ts on them under the supervisor (shared/core/supervisor.py: conceal, hold, resume), simulates the
slave robot and its environment (2)-(4), publishes slave samples."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from ..shared.core.protocol import MasterSample, SlaveSample, encode
from ..shared.core.samples import MasterState
from ..shared.core.sim import (
    SlavePlant,
    UnstableTuning,
    adaptive_nominals,
    check_stability,
    controller_spec,
    make_slave_side,
)
from ..shared.core.supervisor import HOLD, STATE_CODE, SlaveTick
from ..shared.runtime.node import Node, RoleRun, Start, add_common_args, run_role, take_due
from ..shared.runtime.rt import Ticker

EXIT_HELD = 5  # the run ended, but the slave held because the delay exceeded h (unless --allow-hold)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_args(p, "slave")
    p.add_argument("--allow-hold", action="store_true",
                   help=f"exit 0 even if the slave held because the measured delay exceeded h (else {EXIT_HELD})")


def run(args: argparse.Namespace) -> int:
    from ..shared.core.scenario import load

    try:
        scen = load(args.scenario)
        if scen.dgpc.placement != "slave":
            raise ValueError(f"scenario {scen.name!r} has placement = 'operator': the distributed slave "
                             "hosts the DGPC itself; use placement = 'slave'")
        if controller_spec(scen).design_checked:
            for s in adaptive_nominals(scen):  # [playout] h = "auto": every h's design
                check_stability(s)
    except (ValueError, UnstableTuning) as e:
        print(f"teleop slave: refusing to start: {e}", file=sys.stderr)
        return 2
    return run_role("slave", args, _run)


def _run(node: Node) -> int:
    sl = SlaveRun(node)
    if not sl.sync_clock():
        print("teleop slave: the operator's clock service does not answer", file=sys.stderr)
        return 4
    sl.design()
    return sl.run(node.wait_start())


class SlaveRun(RoleRun):
    """One run of the slave: master samples played out at constant h, the supervisor and the DGPC
    (shared/sim.make_slave_side, as in teleop sim), the slave robot and its environment (2)-(4), a
    slave sample sent each tick."""

    TRACES = ("x_s", "v_s", "F_e", "u_s", "w", "dw", "e", "x_m_pred", "ms_delay", "concealed", "x_m_rx", "state",
              "saturated", "period_error_ms")

    def __init__(self, node: Node) -> None:
        args, scen, keys = node.args, node.scen, node.keys
        super().__init__(node, keys.ms_rx, MasterSample, keys.sm_tx, "operator", scen.playout_d("ms") * scen.Ts,
                         ext_len=len(controller_spec(scen).ms_ext))
        self.d_sm = scen.playout_d("sm")  # until the start says the operator's own
        self.ad = None  # [playout] h = "auto": adaptive_rt.AdaptiveEnd, from the start
        node.open_telemetry()
        self.peers = ("operator",) if args.direct else ("operator", "channel")

    def sync_clock(self) -> bool:
        """The operator's clock is the time reference: sync before announcing readiness."""
        node, tracker = self.node, self.tracker
        deadline = time.time() + node.args.wait_start
        while not tracker.sync(8):
            if node.stop.is_set() or time.time() > deadline:
                return False
        tracker.start()
        # a start led by the operator is in its clock: under way or not is judged in ours (node.UNDER_WAY_S)
        node.local_epoch = lambda epoch, leader: epoch - tracker.offset() if leader == "operator" else epoch
        return True

    def design(self) -> None:
        # the controller's design takes up to seconds at d = 1000: before readiness, not after the start
        # supervisor + concealment + controller; with [playout] h = "auto" every d's design, each timed
        self.side = make_slave_side(self.node.scen, self.d, self.d_sm, clock=time.perf_counter)

    def begin(self, start: Start) -> None:
        node, Ts, d = self.node, self.Ts, self.d
        self.N = N = min(self.N, start.steps)
        if start.d_sm is not None and start.d_sm != self.d_sm:  # the operator plays out at its own --playout-h
            self.d_sm = start.d_sm
            self.side.set_feedback_delay(self.d_sm)
        self.rx.bind(node.opener("ms"))  # sealed runs: the operator's samples of this run only
        off = self.tracker.offset()  # operator - slave
        self.rx.set_clock_offset(-off)
        self.epoch = start.epoch - off if start.leader == "operator" else start.epoch
        snap = self.tracker.snapshot()
        node.journal_start(f"{N} steps of {Ts * 1e3:g} ms, h = {d * Ts:.3f} s (d = {d}) toward the slave, {self.d_sm} "
                           f"toward the operator, clock offset operator - slave {off * 1e3:+.2f} ms (bound "
                           f"{snap['bound'] * 1e3:.2f} ms)")
        self.plant = SlavePlant(node.scen.plant, Ts)
        if node.scen.playout.auto:
            from ..shared.runtime.adaptive_rt import AdaptiveEnd

            self.ad = AdaptiveEnd(node, self.rx, d, self.d_sm)
        self.tr = {k: np.full(N, np.nan) for k in self.TRACES}
        self.ticker = Ticker(self.epoch, Ts)
        self.logged_events = 0

    def tick(self, n: int) -> None:
        node, rx, tracker, tr, plant = self.node, self.rx, self.tracker, self.tr, self.plant
        self.ticker.wait(n)
        if node.tick_events(n, self.ticker, tracker) or n % 10 == 0:  # re-based after a clock step, or due
            rx.set_clock_offset(-tracker.offset())
        repeat = False
        if self.ad is None:
            vec, delay, late = take_due(rx, n, self.d, MasterState)
        else:
            vec, delay, late, repeat = self._take_adaptive(n)
        F_e = plant.F_e
        tr["x_s"][n], tr["v_s"][n] = plant.X
        out = self.side.tick(n, vec, plant.X, F_e, peer_alive=node.peer_alive(self.peers), late=late, repeat=repeat)
        plant.step(out.u_s)
        ss = self.side.sample_out(plant.X, plant.F_e, out.u_s)  # the physics and the controller's extras
        self.pub.put(node.seal(encode(SlaveSample(seq=n + 1, k=n + 1, t_send=time.time(), x_s=ss.x_s, v_s=ss.v_s,
                                                  F_e=ss.F_e, u_s=ss.u_s, ext=ss.ext))))
        self.ticker.done()
        tr["F_e"][n], tr["u_s"][n], tr["w"][n], tr["dw"][n], tr["e"][n] = F_e, out.u_s, out.w, out.dw, out.e
        tr["x_m_pred"][n], tr["ms_delay"][n], tr["concealed"][n], tr["x_m_rx"][n] = (
            out.x_m_pred, delay, float(out.concealed), out.ms[0])
        tr["state"][n], tr["saturated"][n] = STATE_CODE[out.state], float(out.saturated)
        tr["period_error_ms"][n] = self.ticker.stats.last_error * 1e3  # per tick (was only in the Rerun part)
        self._report(n, out, delay, F_e)
        self.n_done = n + 1
        node.checkpoint(self.n_done, self.result, self.traces)  # a kill -9 loses at most the last second

    def _take_adaptive(self, n: int) -> tuple:
        """The re-timed take (adaptive_rt); the DGPC re-designed and the concealment re-timed at a switch."""
        ad, side = self.ad, self.side
        got = ad.take(n, MasterState)
        side.sup.events.extend(ad.events)
        ad.events.clear()
        if (ad.own.d, ad.back.d) != (side.d, side.d_sm):
            side.ctrl.set_d(ad.own.d)
            side.retime(ad.own.d, ad.back.d)
        return got

    def _report(self, n: int, out: SlaveTick, delay: float, F_e: float) -> None:
        """Telemetry for the monitor, the supervisor's events, the status message (with the clock)."""
        node, st, tr, rx = self.node, self.rx.buf, self.tr, self.rx
        vals = {"x_s": tr["x_s"][n], "x_m_pred": out.x_m_pred, "x_m_rx": tr["x_m_rx"][n],  # telemetry.FIELDS
                "F_e": F_e, "u_s": out.u_s, "w": out.w, "dw": out.dw, "e": out.e,
                "ms_delay": delay, "ms_depth": st.depth, "ms_late": st.late, "ms_lost": st.lost,
                "ms_duplicates": st.duplicate, "ms_rejected": rx.decoder.rejected_total,
                "state": tr["state"][n], "period_error_ms": tr["period_error_ms"][n],
                "missed": self.ticker.stats.missed}
        self.logged_events = node.report_events(self.side.sup.events, self.logged_events)
        if self.status_due(n, out.state == HOLD):
            snap = self.tracker.snapshot()
            vals.update({"clock_offset": snap["offset"], "clock_bound": snap["bound"],
                         "clock_skew_ppm": snap["skew_ppm"]})
            node.publish_status(state="running", n=n, x_s=float(tr["x_s"][n]), late=st.late, lost=st.lost,
                                delay=None if np.isnan(delay) else float(delay), supervisor=out.state,
                                u_s=float(out.u_s), holds=self.side.sup.holds,
                                clock_offset=snap["offset"], clock_bound=snap["bound"])
        node.log(n, vals)

    def result(self, defer: bool = False) -> dict:  # the final write's and every checkpoint's (defer)
        node, scen, side = self.node, self.node.scen, self.side
        sup = side.summary()
        return {"role": "slave", "controller": scen.controller, "steps": self.n_done, "h_s": self.d * self.Ts, "d": self.d, "d_sm": self.d_sm,
                "epoch_local": self.epoch, "sent": self.n_done, "timing": self.ticker.stats.summary(defer),
                "master_in": self.rx.stats(defer), "concealed": side.sup.concealed, "clock": self.tracker.snapshot(),
                "supervisor": {k: v for k, v in sup.items() if k != "events"}, "events": sup["events"],
                "limits": {"u_max_N": scen.limits.u_max_N, "du_max_N_per_s": scen.limits.du_max_N_per_s},
                "realtime": getattr(node, "realtime", None), "peers": node.liveness.snapshot(),
                "ctl_rejected": dict(node.ctl_rejected), "status_unreadable": node.status_unreadable,
                "status_refused": node.status_reader.counts(),
                "cpu_s": self.cpu_s(), "gc": self.gc_summary(),
                "adaptive": self.ad.summary() | self._design_times() if self.ad is not None else None}

    def _design_times(self) -> dict:
        ms = list(getattr(self.side.ctrl, "design_ms", {}).values())
        return {"designs": len(ms), "design_ms_total": float(sum(ms)), "design_ms_max": max(ms, default=0.0)}

    def finish(self) -> int:
        node, n_done, st, tr = self.node, self.n_done, self.rx.buf, self.tr
        node.publish_status(state="done", n=n_done)
        node.write_result(self.result(), self.traces())
        err = tr["x_s"][:n_done] - tr["x_m_pred"][:n_done]  # against its reference: the master predicted to now
        err = err[np.isfinite(err)]
        u = tr["u_s"][:n_done]
        node.journal_end(f"{n_done} of {self.N} steps; master samples played out {st.taken_ok}, late {st.late}, "
                         f"lost {st.lost}, concealed {self.side.sup.concealed}, holds {self.side.sup.holds}; rms "
                         f"x_s - x_m_pred {1e3 * float(np.sqrt(np.mean(err ** 2))) if err.size else float('nan'):.1f} "
                         f"mm, max |u_s| {float(np.max(np.abs(u))) if n_done else 0.0:.2f} N; missed deadlines "
                         f"{self.ticker.stats.missed}")
        if n_done != self.N:
            return 130
        events = self.side.sup.events
        held_late = any((e["kind"] == "delay_beyond_h" and self.ad is None)  # auto raises h: only a hold for it counts
                        or (e["kind"] == "hold_entered" and "delay_beyond_h" in e["detail"]) for e in events)
        if held_late and not node.args.allow_hold:
            print(f"teleop slave: the measured delay exceeded h = {self.d * self.Ts:g} s and the slave held (see "
                  f"events); raise --playout-h, or pass --allow-hold to accept it (exit {EXIT_HELD})", file=sys.stderr)
            return EXIT_HELD
        return 0
