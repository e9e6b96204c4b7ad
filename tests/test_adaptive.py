"""Issue 22: the adaptive playout delay in the core: the re-timed playout (playout.Retimer), the DGPC
re-designed for a new d with its state carried over (controllers/dgpc_ctl.AdaptiveDGPC), a switch in
the middle of motion (|u_s| and |du_s| against the fault-free run), the [playout] table, and the
offline step-up trace (scenarios/adaptive-h/)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from teleop.shared.core import human, scenario, sim
from teleop.shared.core.adaptive import HChange, PlayoutConfig
from teleop.shared.core.controllers.dgpc_ctl import AdaptiveDGPC, adaptive_designs
from teleop.shared.core.impairments import ImpairmentConfig, load_channel_config
from teleop.shared.core.playout import Retimer
from teleop.shared.core.samples import MasterState

ROOT = Path(__file__).resolve().parents[1]


def takes(r: Retimer, n0: int, n1: int) -> list[tuple[int, bool, int]]:
    return [r.at(n) for n in range(n0, n1)]


def test_retimer_stepwise_raise_repeats_one_period_per_tick():
    r = Retimer(2, "stepwise")
    takes(r, 0, 10)
    r.schedule(10, 5)
    got = takes(r, 10, 16)
    # d 3, 4, 5: k = n - d stays at 7 (the last taken), so the sample repeats three times; its age is d
    assert got == [(7, True, 3), (7, True, 4), (7, True, 5), (8, False, 5), (9, False, 5), (10, False, 5)]
    assert r.repeats == 3 and r.skips == 0 and not r.pending


def test_retimer_at_once_and_lowering():
    r = Retimer(2, "at-once")
    takes(r, 0, 10)
    r.schedule(10, 5)
    assert takes(r, 10, 14) == [(7, True, 5), (7, True, 5), (7, True, 5), (8, False, 5)]
    r.schedule(20, 2)
    takes(r, 14, 20)
    assert r.at(20) == (18, False, 2)  # at once: k jumps 14 -> 18, three steps skipped
    assert r.skips == 3
    s = Retimer(5, "stepwise", lower_every=2)
    takes(s, 0, 10)
    s.schedule(10, 3)
    # one period every 2 ticks: d 4, 4, 3; k skips 5 and 8
    assert takes(s, 10, 15) == [(6, False, 4), (7, False, 4), (9, False, 3), (10, False, 3), (11, False, 3)]
    assert s.skips == 2
    with pytest.raises(ValueError, match="retime"):
        Retimer(2, "sometimes")


def test_retimer_rewind_retakes_the_missed_steps():
    """A raise proposed in a gap: at once, and the steps consumed (missing) in the gap are retaken
    from their late copies, from n - d_new on, until k passes the highest consumed."""
    r = Retimer(1, "stepwise")
    takes(r, 0, 20)  # k = n - 1: 18 is the last consumed
    r.schedule(20, 6, rewind=True)
    got = []
    for n in range(20, 28):
        got.append((*r.at(n), r.retake))
    # k = 14 .. 18 retaken (they were consumed at d = 1), then 19, 20, 21 taken as new
    assert got == [(14, False, 6, True), (15, False, 6, True), (16, False, 6, True), (17, False, 6, True),
                   (18, False, 6, True), (19, False, 6, False), (20, False, 6, False), (21, False, 6, False)]
    assert r.retakes == 5 and r.repeats == 0 and not r.pending


def _paper(h: float, **playout) -> scenario.Scenario:
    s = scenario.load("paper-1")
    s = replace(s, dgpc=replace(s.dgpc, h=h), delay_ms=h, delay_sm=h)
    return replace(s, playout=PlayoutConfig(h="auto", **playout)) if playout else s


def test_switch_and_back_carries_the_state_exactly():
    """set_d(d2) then set_d(d1) before a step gives the very step of a DGPC never switched: every
    register the step reads (internal model, w, dw, the command applied, the F_e history) is handed
    over and back without loss."""
    scen = _paper(0.3)
    designs, _ = adaptive_designs(scen, range(4, 9))
    a, b = AdaptiveDGPC(designs, 6), AdaptiveDGPC(designs, 6)
    rng = np.random.default_rng(3)
    for n in range(60):
        ms = MasterState(*rng.normal(size=4))
        X_s, F_e = rng.normal(size=2), float(rng.normal())
        if n % 7 == 3:
            a.set_d(4 if n % 2 else 8)
            a.set_d(6)
        oa, ob = a.control(n, ms, X_s, F_e, None), b.control(n, ms, X_s, F_e, None)
        assert oa.u_s == ob.u_s and oa.dw == ob.dw
    assert a.switches == 2 * 9


def test_design_for_every_d_is_the_design_of_that_h():
    scen = _paper(0.3)
    designs, ms = adaptive_designs(scen, range(2, 5), clock=iter(np.arange(0.0, 1.0, 0.001)).__next__)
    assert sorted(designs) == [2, 3, 4] and all(D.cfg.d == d for d, D in designs.items())
    assert ms == pytest.approx({2: 1.0, 3: 1.0, 4: 1.0})  # the clock is the caller's: one tick per read


def _mid_motion(retime: str, changes: bool = True) -> tuple[np.ndarray, sim.Loop]:
    """paper-1 with h = 0.3 s (channel 0.29 s, constant), and h switched by agreement: 0.3 -> 0.7 s at 15 s,
    0.7 -> 0.3 s at 25 s, both directions, in the middle of the motion (the delay manager never lowers here)."""
    scen = _paper(0.3, h_max=1.0, retime=retime, down_hold_s=1000.0) if changes else _paper(0.3)
    ch = {"ms": ImpairmentConfig(delay_s=0.29), "sm": ImpairmentConfig(delay_s=0.29)}
    loop = sim.Loop(scen, sim.make_links(scen, ch, 1))
    oper = human.make(scen, np.arange(scen.steps) * scen.Ts)
    plan = [HChange(dr, 6, 14, 290, 300, "raise", "test") for dr in ("ms", "sm")] + \
        [HChange(dr, 14, 6, 490, 500, "lower", "test") for dr in ("ms", "sm")]
    u = np.zeros(scen.steps)
    for n in range(scen.steps):
        for c in plan if changes else ():
            if c.n == n:
                loop.adaptive[c.direction].agree(c)
        out, *_ = loop.step(oper.force(n, loop.master.X))
        u[n] = out.u_s
    return u, loop


def test_switch_in_mid_motion_has_no_jump():
    """Stepwise, the switches keep |u_s| within 1.5x the fault-free run's maximum and every |du_s| below
    0.5 N per period (the rate limit is 2 N; the fault-free run's largest is 0.22 N); at once, the raise
    hands a sample younger than the design's d (the reference runs ahead of the present) and hits the
    rate limit: measured 0.45 N stepwise against 2.0 N (saturated) at once."""
    u0, _ = _mid_motion("stepwise", changes=False)
    u1, loop = _mid_motion("stepwise")
    assert np.max(np.abs(u1)) <= 1.5 * np.max(np.abs(u0))
    assert np.max(np.abs(np.diff(u1))) < 0.5
    kinds = [e["kind"] for e in loop.side.sup.events]
    assert kinds == ["h_changed", "h_changed"]  # no saturation, no hold: the two changes and nothing else
    assert [e["kind"] for e in loop.op.sup.events] == ["h_changed", "h_changed"]
    assert loop.ctrl.d == 6 and loop.ctrl.switches == 16  # 6 -> 14 and back, one period at a time
    u2, _ = _mid_motion("at-once")
    assert np.max(np.abs(np.diff(u2))) > 1.9


def test_playout_table_and_refusals(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('base = "paper-1"\n[playout]\nh = "auto"\nh_min = 0.1\nh_max = 1.5\nquantile = 0.99\nmargin = 0.02\n')
    s = scenario.load(str(f))
    assert s.playout.auto and s.playout.h_max == 1.5 and s.playout.quantile == 0.99 and s.playout.margin == 0.02
    assert s.playout_d("ms") == 20
    f.write_text('base = "paper-1"\ncontroller = "pd"\n[playout]\nh = "auto"\n')
    with pytest.raises(ValueError, match="give \\[playout\\] h a number or use dgpc"):
        scenario.load(str(f))
    f.write_text('base = "paper-1"\n[playout]\nh = "sometimes"\n')
    with pytest.raises(ValueError, match='give a number of seconds or "auto"'):
        scenario.load(str(f))
    f.write_text('base = "paper-1"\n[playout]\nh = 0.4\n')
    assert scenario.load(str(f)).playout_d("sm") == 8


def test_hchange_message_round_trip_and_refusals():
    ch = HChange("ms", 2, 17, 218, 222, "raise", "why")
    assert HChange.from_dict(ch.to_dict()) == ch
    for bad in ({**ch.to_dict(), "n_switch": 100}, {**ch.to_dict(), "d_new": -1}, {**ch.to_dict(), "direction": "x"},
                {"direction": "ms"}, [1, 2]):
        with pytest.raises(ValueError):
            HChange.from_dict(bad)


def test_step_up_trace_offline():
    """0.065 s -> 0.765 s at 10 s (the issue's 0.1 -> 0.8 s less 35 ms): the 0.7 s gap is a lost link (no hold
    for delay beyond h), h rises once per direction to 0.8 s, an event each, and tracking resumes at the new h."""
    scen = _paper(0.05, h_max=2.0)
    scen = replace(scen, duration=20.0)
    chan = load_channel_config(ROOT / "scenarios" / "adaptive-h" / "step-up.toml", 0.0, 0.0)
    res = sim.simulate(scen, check=False, channel=chan, poles=False)
    sl = res.supervisor["slave"]
    holds = [e for e in sl["events"] if e["kind"] == "hold_entered"]
    assert len(holds) == 1 and holds[0]["detail"].startswith("link_lost")
    changes = [e for e in sl["events"] + res.supervisor["operator"]["events"] if e["kind"] == "h_changed"]
    assert len(changes) == 2 and all("0.05 s -> 0.8 s" in e["detail"] for e in changes)
    assert res.traces["h_ms"][-1] == pytest.approx(0.8) and res.traces["h_sm"][-1] == pytest.approx(0.8)
    # the gap (0.75 s), 3 samples to see, the lead; then the rewind: the late copies from n_switch on
    assert 0.7 <= sl["time_in_state_s"]["HOLD"] <= 1.0
    assert res.links["ms"]["retaken"] > 0
    assert res.traces["state"][-1] in (0.0, 3.0)  # TRACKING or RESUMING, not HOLD


def test_adaptive_h_script_quick(capsys):
    """scripts/adaptive_h.py, the rerunnable table of docs/adaptive-h.md, on one trace for 25 s."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("adaptive_h", ROOT / "scripts" / "adaptive_h.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--only", "step-down", "--duration", "25"]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| step-down")]
    assert [r.split("|")[2].strip() for r in rows] == ["max", "start", "auto (stepwise)"]
    rms = {r.split("|")[2].strip(): float(r.split("|")[4]) for r in rows}
    assert rms["auto (stepwise)"] < rms["max"]  # h comes down over 17.9-20.5 s: 4.5 s at 0.05 s
    assert "delay_beyond_h" not in rows[2]


def test_teleop_sim_playout_h_auto(tmp_path, capsys):
    """`teleop sim --playout-h auto --channel-config` writes a run with the h changes as events; auto
    without a channel, or with a controller that cannot switch, is refused with what to change (exit 2)."""
    import json

    from teleop.shared.cli import main

    chan = ROOT / "scenarios" / "adaptive-h" / "step-down.toml"
    out = tmp_path / "o"
    assert main(["sim", "--playout-h", "auto", "--channel-config", str(chan), "--duration", "25", "--out", str(out),
                 "--no-figure", "--no-recording"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    slave = [e["detail"][:24] for e in m["events"] if e["kind"] == "h_changed" and e["role"] == "slave"]
    # paper-1 starts at h = 1 s: down to what the trace's 0.765 s needs, then, after its step, to 0.05 s
    assert slave == ["h_ms 1 s -> 0.75 s (d 20", "h_ms 0.75 s -> 0.05 s (d"]
    assert main(["sim", "--playout-h", "auto", "--duration", "5", "--out", str(out)]) == 2
    assert "needs --channel-config" in capsys.readouterr().err
    assert main(["sim", "--playout-h", "auto", "--controller", "pd", "--channel-config", str(chan),
                 "--duration", "5", "--out", str(out)]) == 2
    assert "switches the DGPC's design only" in capsys.readouterr().err
