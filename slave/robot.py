"""`teleop slave`: the remote robot. Plays master samples out at a constant delay h, runs the
DGPC at Ts on them under the supervisor (shared/supervisor.py: conceal, hold, resume), simulates the
slave robot and its environment (2)-(4), publishes slave samples."""

from __future__ import annotations

import argparse
import resource
import sys
import time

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
from teleop.shared.sim import SlavePlant, UnstableTuning, check_stability, make_slave_side
from teleop.shared.supervisor import HOLD, STATE_CODE

EXIT_HELD = 5  # the run ended, but the slave held because the delay exceeded h (unless --allow-hold)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_args(p, "slave")
    p.add_argument("--allow-hold", action="store_true",
                   help=f"exit 0 even if the slave held because the measured delay exceeded h (else {EXIT_HELD})")


def run(args: argparse.Namespace) -> int:
    from teleop.shared.scenario import load

    try:
        scen = load(args.scenario)
        if scen.dgpc.placement != "slave":
            raise ValueError(f"scenario {scen.name!r} has placement = 'operator': the distributed slave "
                             "hosts the DGPC itself; use placement = 'slave'")
        if scen.controller == "dgpc":
            check_stability(scen)
    except (ValueError, UnstableTuning) as e:
        print(f"teleop slave: refusing to start: {e}", file=sys.stderr)
        return 2
    return run_role("slave", args, _run)


def _run(node: Node) -> int:
    args, scen, keys = node.args, node.scen, node.keys
    node.install_signals()
    Ts, N = scen.Ts, scen.steps
    d = playout_steps(args, scen.delay_ms, Ts)
    d_sm = scen.samples(scen.delay_sm)
    ms_in = PlayoutWorker(node.session, keys.ms_rx, d * Ts, expect=MasterSample, Ts=Ts, auth=node.auth)
    node.on_close(ms_in.close)
    pub = sample_publisher(node.session, keys.sm_tx)
    tracker = ClockTracker(node.session, keys.clock("operator"))
    node.on_close(tracker.close)
    node.open_telemetry()
    # the operator's clock is the time reference: sync before announcing readiness
    deadline = time.time() + args.wait_start
    while not tracker.sync(8):
        if node.stop.is_set() or time.time() > deadline:
            print("teleop slave: the operator's clock service does not answer", file=sys.stderr)
            return 4
    tracker.start()
    # a start led by the operator is in its clock: under way or not is judged in ours (node.UNDER_WAY_S)
    node.local_epoch = lambda epoch, leader: epoch - tracker.offset() if leader == "operator" else epoch
    # the controller's design takes up to seconds at d = 1000: before readiness, not after the start
    side = make_slave_side(scen, d, d_sm)  # supervisor + concealment + controller, as in teleop sim
    start = node.wait_start()
    if start is None:
        print("teleop slave: no start message (is the leader running?)", file=sys.stderr)
        return 4
    N = min(N, start.steps)
    if start.d_sm is not None and start.d_sm != d_sm:  # the operator plays out at its own --playout-h
        d_sm = start.d_sm
        side.set_feedback_delay(d_sm)
    ms_in.bind(node.opener("ms"))  # sealed runs: the operator's samples of this run only
    off = tracker.offset()  # operator - slave
    ms_in.set_clock_offset(-off)
    epoch = start.epoch - off if start.leader == "operator" else start.epoch
    snap = tracker.snapshot()
    node.journal_start(f"{N} steps of {Ts * 1e3:g} ms, h = {d * Ts:.3f} s (d = {d}) toward the slave, {d_sm} toward the operator, clock offset "
                       f"operator - slave {off * 1e3:+.2f} ms (bound {snap['bound'] * 1e3:.2f} ms)")
    plant = SlavePlant(scen.plant, Ts)
    names = ("x_s", "v_s", "F_e", "u_s", "w", "dw", "e", "x_m_pred", "ms_delay", "concealed", "x_m_rx", "state",
             "saturated", "period_error_ms")
    tr = {k: np.full(N, np.nan) for k in names}
    ticker = Ticker(epoch, Ts)
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    n_done = 0
    logged_events = 0
    peers = ("operator",) if args.direct else ("operator", "channel")

    def result() -> dict:  # the final write's and every checkpoint's
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        sup = side.summary()
        return {"role": "slave", "steps": n_done, "h_s": d * Ts, "d": d, "d_sm": d_sm, "epoch_local": epoch,
                "sent": n_done, "timing": ticker.stats.summary(), "master_in": ms_in.stats(),
                "concealed": side.sup.concealed, "clock": tracker.snapshot(),
                "supervisor": {k: v for k, v in sup.items() if k != "events"}, "events": sup["events"],
                "limits": {"u_max_N": scen.limits.u_max_N, "du_max_N_per_s": scen.limits.du_max_N_per_s},
                "realtime": getattr(node, "realtime", None), "peers": node.liveness.snapshot(),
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
            ms_in.set_clock_offset(-tracker.offset())
        for ev in node.liveness.drain_events():  # peer_seen / peer_lost / peer_back
            if ev["kind"] != "peer_seen":
                node.event(ev["kind"], ev["role"], n=n)
        if n % 10 == 0:
            ms_in.set_clock_offset(-tracker.offset())
        j = n - d
        delay = np.nan
        if j <= 0:
            vec = np.zeros(4)  # zero initial conditions, known to both ends
        else:
            got = ms_in.take(j)
            s = got.sample if got is not None else None
            vec = None
            if s is not None:
                vec = np.array([s.x_m, s.v_m, s.F_h, s.F_e_felt])
                delay = got.delay
        late = len(ms_in.drain_late())
        alive = [node.liveness.alive(r) for r in peers]
        peer_alive = False if any(a is False for a in alive) else None
        F_e = plant.F_e
        tr["x_s"][n], tr["v_s"][n] = plant.X
        out = side.tick(n, vec, plant.X, F_e, peer_alive=peer_alive, late=late)
        new = plant.step(out.u_s)
        pub.put(node.seal(encode(SlaveSample(seq=n + 1, k=n + 1, t_send=time.time(), x_s=float(new[0]),
                                             v_s=float(new[1]), F_e=float(new[2]), u_s=float(out.u_s)))))
        ticker.done()
        tr["F_e"][n], tr["u_s"][n], tr["w"][n], tr["dw"][n], tr["e"][n] = F_e, out.u_s, out.w, out.dw, out.e
        tr["x_m_pred"][n], tr["ms_delay"][n], tr["concealed"][n], tr["x_m_rx"][n] = (
            out.x_m_pred, delay, float(out.concealed), out.ms[0])
        tr["state"][n], tr["saturated"][n] = STATE_CODE[out.state], float(out.saturated)
        tr["period_error_ms"][n] = ticker.stats.last_error * 1e3  # per tick (was only in the Rerun part)
        st = ms_in.buf
        vals = {"x_s": tr["x_s"][n], "x_m_pred": out.x_m_pred, "x_m_rx": tr["x_m_rx"][n],  # telemetry.FIELDS
                "F_e": F_e, "u_s": out.u_s, "w": out.w, "dw": out.dw, "e": out.e,
                "ms_delay": delay, "ms_depth": st.depth, "ms_late": st.late, "ms_lost": st.lost,
                "ms_duplicates": st.duplicate, "ms_rejected": ms_in.decoder.rejected_total,
                "state": tr["state"][n], "period_error_ms": tr["period_error_ms"][n],
                "missed": ticker.stats.missed}
        logged_events = node.report_events(side.sup.events, logged_events)
        if n % 10 == 0 or out.state == HOLD:
            snap = tracker.snapshot()
            vals.update({"clock_offset": snap["offset"], "clock_bound": snap["bound"],
                         "clock_skew_ppm": snap["skew_ppm"]})
            node.publish_status(state="running", n=n, x_s=float(tr["x_s"][n]), late=st.late, lost=st.lost,
                                delay=None if np.isnan(delay) else float(delay), supervisor=out.state,
                                u_s=float(out.u_s), holds=side.sup.holds,
                                clock_offset=snap["offset"], clock_bound=snap["bound"])
        node.log(n, vals)
        n_done = n + 1
        node.checkpoint(n_done, result, traces)  # a kill -9 loses at most the last second
    node.publish_status(state="done", n=n_done)
    node.write_result(result(), traces())
    st = ms_in.buf
    err = tr["x_s"][:n_done] - tr["x_m_rx"][:n_done]  # against the master's position as played out (t - h)
    err = err[np.isfinite(err)]
    u = tr["u_s"][:n_done]
    node.journal_end(f"{n_done} of {N} steps; master samples played out {st.taken_ok}, late {st.late}, lost "
                     f"{st.lost}, concealed {side.sup.concealed}, holds {side.sup.holds}; rms x_s - x_m(t-h) "
                     f"{1e3 * float(np.sqrt(np.mean(err ** 2))) if err.size else float('nan'):.1f} mm, max |u_s| "
                     f"{float(np.max(np.abs(u))) if n_done else 0.0:.2f} N; missed deadlines {ticker.stats.missed}")
    if n_done != N:
        return 130
    held_late = any(e["kind"] == "delay_beyond_h" or (e["kind"] == "hold_entered" and "delay_beyond_h" in e["detail"])
                    for e in side.sup.events)
    if held_late and not args.allow_hold:
        print(f"teleop slave: the measured delay exceeded h = {d * Ts:g} s and the slave held (see events); "
              f"raise --playout-h, or pass --allow-hold to accept it (exit {EXIT_HELD})", file=sys.stderr)
        return EXIT_HELD
    return 0
