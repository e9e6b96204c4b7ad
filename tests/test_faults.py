"""Distributed fault tests of issue 7 ("Done when", second bullet), fast variants: real processes over
real Zenoh on loopback, paper-1 shortened to 8-14 s with the faults placed early. The full matrix
(30 s runs, the issue's exact parameters) is scripts/fault_matrix.py, whose functions these tests
call; `pytest -s` prints each run's row of the matrix table.

Bounds, each run: no crash of the survivors; max |u_s| <= 1.5 x the fault-free max of the same
duration (teleop.shared.core.sim.simulate, 3.90 N for paper-1 from 12 s on); x_s within the fault-free
envelope +- 5 cm; hold entered within max_conceal + 1 = 4 periods of the last sample used; slave
displacement while holding <= 1 cm after the braking phase (the first 2 s of a hold); no orphan
process 2 s after the end; summary.json written; every sample accounted for.

`teleop run` stops the survivors 0.1 s after the operator or the slave dies, while the samples
still in flight (h = 1 s) keep coming, so what a survivor does alone (the slave holds, the felt
force fades) is tested with the processes started by hand (fault_peer_kill_by_hand). The whole
file takes about 4-5 minutes on the shared 2-core machine."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from teleop.shared.commands.orchestrate import EXIT_CRASHED, EXIT_HELD

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc, PR_SET_PDEATHSIG, pgrep")

ROOT = Path(__file__).resolve().parents[1]
TS = 0.05
H = 1.0


def _load_matrix():
    spec = importlib.util.spec_from_file_location("fault_matrix", ROOT / "scripts" / "fault_matrix.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


fm = _load_matrix()
MAX_CONCEAL = fm.max_conceal()
HOLD_LATENCY = MAX_CONCEAL + 1  # periods from the last sample used to hold_entered


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("faults")


def _show(label: str, r: dict) -> None:
    print(f"\n{fm.table([(label, r)])}")
    for line in fm.notes([(label, r)]):
        print(line)


def _kinds(events: list[dict], role: str) -> list[str]:
    return [e["kind"] for e in events if e.get("role") == role]


def check_bounds(r: dict, *, identity: tuple[str, ...] = ("ms", "sm")) -> dict:
    """The bounds every faulted run must keep; returns the metrics."""
    m = r["metrics"]
    assert m["survivors"]["ok"], m["survivors"]
    assert m["summary_written"]
    assert m["orphans"] == [], m["orphans"]
    assert m["u_ratio"] <= fm.U_RATIO_MAX, (m["max_abs_u_s_N"], m["reference"])
    assert m["envelope_excess_m"] <= fm.ENVELOPE_M, (m["x_s_range_m"], m["reference"])
    for h in m["slave_holds"]:
        assert h["latency_periods"] is not None and h["latency_periods"] <= HOLD_LATENCY, h
    hd = m["hold_disp"]["max_after_brake_m"]
    assert hd is None or hd <= fm.HOLD_DISP_M, m["hold_disp"]
    for d in identity:
        assert m["identity_ok"][d] is True, (d, m["counts"])
    for d in ("ms", "sm"):
        assert m["receiver_identity_ok"][d] in (True, None), (d, m["receiver_identity_ok"])
    return m


def _late(m: dict) -> dict[str, int]:
    return {d: (m["counts"][d]["late"] or 0) for d in ("ms", "sm")}


def _hold_after(m: dict) -> dict:
    """The slave's first hold_entered from the fault's tick on."""
    return next(h for h in m["slave_holds"] if h["n"] >= m["fault_tick"] - 1)


def check_exit(rc: int | None, m: dict, held_rc: int) -> None:
    """0, or held_rc (the slave held for delay beyond h: teleop run 7, the slave itself 5) only if
    samples really arrived late. Nothing here delays a sample beyond h, but on this shared 2-core
    machine stalls of 100-250 ms of every process at once (other work on it) make single samples
    late, and one late arrival within late_memory_s (2 s) of a hold labels that hold delay_beyond_h
    (measured: GE seed 1 and the channel kill exited 7 that way; see the report)."""
    if rc == held_rc:
        assert sum(_late(m).values()) > 0, ("held for delay beyond h without a late sample", m["counts"])
        warnings.warn(f"the slave held for delay beyond h after late samples {_late(m)} (scheduling stalls: "
                      f"period error max {m.get('period_error_max_ms')} ms)", stacklevel=2)
    else:
        assert rc == 0, rc


def check_same_faults(m: dict) -> None:
    """The distributed run equals `teleop sim --channel-config` with the same seed, step for step,
    whenever both ends missed exactly the samples the offline model misses (same_inputs); a sample
    made late by a scheduling stall is an input the model does not have."""
    assert m["same_faults_diff_m"] is not None
    si = m["same_inputs_first_diff_tick"]
    if all(v is None for v in si.values()):
        assert m["same_faults_diff_m"] <= 1e-9, m["same_faults_diff_m"]
    else:  # only a late sample may make the difference (a lost one the model did not lose is a bug)
        assert sum(_late(m).values()) > 0, ("missing samples differ from the offline model's", si, m["counts"])
        warnings.warn(f"same-faults equality not checked: missing samples differ from the offline model's from "
                      f"tick {si} (late samples {_late(m)}); difference {m['same_faults_diff_m']:.3g} m", stacklevel=2)


# ---- 1, 2: loss --------------------------------------------------------------------------------

def test_bernoulli_loss_30_percent_both_directions(work):
    r = fm.fault_loss(work, duration=12, p=0.3, seed=1)
    _show("bernoulli 30 %, 12 s", r)
    m = check_bounds(r)
    check_exit(r["facts"]["rc"], m, EXIT_HELD)
    for d in ("ms", "sm"):
        c = m["counts"][d]
        assert 0.2 < c["lost"] / c["consumed"] < 0.4, (d, c)  # the loss was there
    assert m["holds"]["slave"] >= 1 and m["time_in_state_s"]["slave"]["CONCEALING"] > 1.0
    check_same_faults(m)


def test_gilbert_elliott_bursts(work):
    r = fm.fault_gilbert(work, duration=12, seed=1)  # seed 1: five bursts longer than max_conceal at the slave
    _show("gilbert-elliott seed 1, 12 s", r)
    m = check_bounds(r)
    check_exit(r["facts"]["rc"], m, EXIT_HELD)
    assert m["holds"]["slave"] >= 2, m["holds"]
    assert _kinds(m["events"], "slave").count("hold_left") >= 2
    check_same_faults(m)


# ---- 3: outage ---------------------------------------------------------------------------------

def test_ms_outage_holds_still_and_resumes_without_a_jump(work):
    # The edges are half a period off the tick grid: sample k is stamped a fraction of a millisecond
    # after (k - 1) Ts, and the channel compares that stamp with its own estimate of the start in the
    # sender's clock (off by about as much), so an edge ON the grid (4.0 s) drops the sample of tick 80
    # in some runs and not in others, while `teleop sim` always drops it: the same-faults equality
    # then fails by millimetres (measured 3.8 mm; channel dropped k 82..141, the offline model k
    # 81..140). scripts/fault_matrix.py keeps the on-grid 10 s / 15 s and reports it.
    start, length = 4.0 + TS / 2, 3.0
    r = fm.fault_outage(work, duration=14, start=start, length=length)
    _show("ms outage 3 s at 4.025 s, 14 s", r)
    m = check_bounds(r)
    check_exit(r["facts"]["rc"], m, EXIT_HELD)
    assert r["facts"]["channel_dropped_k"] == r["facts"]["nominal_dropped_k"] == [82, 141], r["facts"]
    h = _hold_after(m)
    assert h["reason"] == "link_lost" or (h["reason"] == "delay_beyond_h" and sum(_late(m).values())), h
    # the last sample before the outage (k = 81, sent during tick 80) is used at tick 81 + d; HOLD
    # max_conceal + 1 periods later
    assert m["hold_latency_vs_fault_periods"] == HOLD_LATENCY, m["hold_latency_vs_fault_periods"]
    seg = next(g for g in m["hold_disp"]["segments"] if g["start"] == h["n"])
    assert seg["length_s"] > fm.HOLD_BRAKE_S + 0.5, seg  # long enough to measure after braking
    assert m["hold_disp"]["max_after_brake_m"] <= fm.HOLD_DISP_M, m["hold_disp"]
    # samples back (outage end + h) -> hold_left; the resume keeps max |u_s| within the bound (checked)
    left = [e for e in m["events"] if e["role"] == "slave" and e["kind"] == "hold_left"]
    assert left and left[0]["t_s"] >= start + length + H, left
    check_same_faults(m)


# ---- 4: channel kill ---------------------------------------------------------------------------

def test_channel_killed_and_restarted_the_slave_holds_and_rejoins(work):
    r = fm.fault_channel_kill(work, duration=14, at=3.0, restart_after=4.0)
    _show("channel kill -9 at 3 s, restarted 4 s later, 14 s", r)
    m = check_bounds(r)
    check_exit(r["facts"]["rc"], m, EXIT_HELD)  # the run completes: the channel runs again at the end
    kinds = _kinds(m["events"], "slave")
    assert "hold_entered" in kinds and "hold_left" in kinds[kinds.index("hold_entered"):], kinds
    orch = _kinds(m["events"], "orchestrator")
    assert orch.index("channel_lost") < orch.index("child_restarted"), orch
    # the last sample the dead channel forwarded is used at most one period after the kill
    assert m["hold_latency_vs_fault_periods"] <= HOLD_LATENCY + 1, m["hold_latency_vs_fault_periods"]
    assert m["hold_disp"]["max_after_brake_m"] is not None  # a hold of about 5 s, measured


# ---- 5, 6: operator or slave killed --------------------------------------------------------------

@pytest.mark.parametrize("role", ["operator", "slave"])
def test_peer_killed_under_teleop_run_is_reported_and_the_rest_stop(work, role):
    r = fm.fault_peer_kill(work, role, duration=14, at=3.0)
    _show(f"{role} kill -9 at 3 s (teleop run)", r)
    f, m = r["facts"], r["metrics"]
    assert f["rc"] == EXIT_CRASHED, f
    assert f["report_latency_s"] is not None and f["report_latency_s"] < 1.0 + 1.0, f  # POLL_S 0.1 s + load
    assert "SIGKILL" in f["report_line"]
    assert m["survivors"]["ok"], m["survivors"]  # stopped cleanly (0 or 130), no traceback
    assert m["orphans"] == [] and m["summary_written"]
    assert m["partial"] is True
    s = json.loads((Path(f["out"]) / "summary.json").read_text())
    assert role in s["partial_parts"]
    assert any(e["kind"] == "child_exited" and role in e["detail"] for e in s["events"])
    assert m["u_ratio"] <= fm.U_RATIO_MAX and m["envelope_excess_m"] <= fm.ENVELOPE_M
    assert all(v in (True, None) for v in m["receiver_identity_ok"].values()), m["receiver_identity_ok"]


@pytest.fixture(scope="module")
def operator_killed(work) -> dict:
    return fm.fault_peer_kill_by_hand(work, "operator", duration=8, at=3.0)


@pytest.fixture(scope="module")
def slave_killed(work) -> dict:
    return fm.fault_peer_kill_by_hand(work, "slave", duration=8, at=3.0)


def test_operator_killed_the_slave_runs_on_and_holds_still(operator_killed):
    """Started by hand (as on separate hosts), so the slave outlives the operator: it uses the
    master samples still in flight (h), then holds (peer_lost) and stays still to the end."""
    r = operator_killed
    _show("operator kill -9 at 3 s (by hand), 8 s", r)
    m = check_bounds(r, identity=("sm",))  # ms: see test_summary_counts_the_samples_of_a_killed_sender
    check_exit(r["facts"]["rcs"]["slave"], m, fm.SLAVE_EXIT_HELD)
    assert r["facts"]["rcs"]["channel"] == 0, r["facts"]["rcs"]
    h = m["slave_holds"][-1]  # the last one lasts to the end (a stall before may add one)
    assert h["reason"] == "peer_lost" or (h["reason"] == "delay_beyond_h" and sum(_late(m).values())), h
    # the operator's last sample was sent before the kill and is used h later (+ one period)
    assert m["hold_latency_vs_fault_periods"] <= HOLD_LATENCY + 1, m["hold_latency_vs_fault_periods"]
    seg = m["hold_disp"]["segments"][-1]
    assert seg["end"] == 8 / TS - 1, seg  # held to the end
    assert m["hold_disp"]["max_after_brake_m"] <= fm.HOLD_DISP_M, m["hold_disp"]
    assert m["receiver_identity_ok"]["ms"] is True


def test_slave_killed_the_operator_feels_the_force_fade_to_zero(slave_killed):
    r = slave_killed
    _show("slave kill -9 at 3 s (by hand), 8 s", r)
    m = r["metrics"]
    assert r["facts"]["rcs"]["operator"] == 0 and r["facts"]["rcs"]["channel"] == 0, r["facts"]["rcs"]
    assert m["survivors"]["ok"] and m["orphans"] == [] and m["summary_written"]
    h = m["operator_holds"][-1]  # the one that lasts to the end (a stall before may add one)
    assert h["reason"] == "peer_lost" or (h["reason"] == "delay_beyond_h" and sum(_late(m).values())), h
    assert h["latency_periods"] <= HOLD_LATENCY, h
    fade = m["felt_fade"]
    # felt force to 0 within felt_ramp_s + max_conceal + 1 periods of the last slave sample (which was
    # sent before the kill and is used h later: from the kill itself that is h more)
    assert fade["fade_from_last_sample_s"] <= fade["bound_s"] + 1e-9, fade
    op = np.load(Path(r["facts"]["out"]) / "parts" / "operator.npz")
    assert np.all(op["F_e_felt"][fade["gain_zero_tick"]:] == 0.0)  # nothing felt from a dead robot
    assert m["identity_ok"]["ms"] is True and m["receiver_identity_ok"]["sm"] is True


def test_summary_counts_the_samples_of_a_killed_sender(operator_killed, slave_killed):
    assert operator_killed["metrics"]["identity_ok"]["ms"] is True, operator_killed["metrics"]["counts"]
    assert slave_killed["metrics"]["identity_ok"]["sm"] is True, slave_killed["metrics"]["counts"]


# ---- 7: orchestrator (router) killed -------------------------------------------------------------

def test_orchestrator_killed_children_gone_within_2_s_and_summarised_afterwards(work):
    r = fm.fault_orchestrator_kill(work, duration=14, at=3.0)
    _show("orchestrator kill -9 at 3 s", r)
    f, m = r["facts"], r["metrics"]
    assert f["left_after_2s"] == [] and f["children_gone_s"] <= 2.0, f
    assert m["orphans"] == []
    for role, doc in f["child_results"].items():  # PR_SET_PDEATHSIG: SIGTERM, each wrote its final result
        assert doc is not None and doc["partial"] is False, (role, doc)
        assert any("SIGTERM" in s for s in doc["signal"]), (role, doc)
    assert f["summarize_rc"] == 0, f["summarize_err"]
    check_bounds(r)


# ---- 8: delay beyond h -------------------------------------------------------------------------

def test_teleop_run_passes_allow_hold_to_the_slave():
    from teleop.shared.commands.orchestrate import _child_cmd, add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    for argv, want in (([], False), (["--allow-hold"], True)):
        a = p.parse_args(argv)
        assert ("--allow-hold" in _child_cmd("slave", a, "tcp/127.0.0.1:1", "n", Path("."), "r", None)) is want
        assert "--allow-hold" not in _child_cmd("operator", a, "tcp/127.0.0.1:1", "n", Path("."), "r", None)


def test_delay_rising_beyond_h_holds_says_so_and_fails_the_run(work):
    switch = 100  # the ms delay is 1.0 s (= h) for samples 1..99, then 2.0 s
    r = fm.fault_delay_beyond_h(work, duration=10, switch_at=switch)
    _show("ms delay 1 -> 2 s at sample 100, 10 s", r)
    f, m = r["facts"], r["metrics"]
    check_bounds(r)
    h = _hold_after(m)
    assert m["hold_latency_vs_fault_periods"] == HOLD_LATENCY, m["hold_latency_vs_fault_periods"]
    seg = m["hold_disp"]["segments"][-1]
    assert seg["start"] == h["n"] and seg["end"] == 10 / TS - 1, seg  # no resume: every later sample is late
    assert m["counts"]["ms"]["late"] > 20
    assert f["delay_beyond_h_reported"], [e for e in m["events"] if e["role"] == "slave"]
    assert f["rc"] == EXIT_HELD, (f["rc"], f["stderr"])
    assert any(e["kind"] == "slave_held" for e in m["events"])
    check_same_faults(m)


# ---- 9: clock step -----------------------------------------------------------------------------

def test_slave_wall_clock_step_no_burst_no_lasting_open_loop(work):
    step, at, duration = 2.5, 3.0, 8
    try:
        r = fm.fault_clock_step(work, duration=duration, at=at, step=step, slave_args=fm.CLOCK_SLAVE_ARGS)
    except RuntimeError as e:
        if "libfaketime" in str(e):
            pytest.skip(str(e))
        raise
    _show("slave wall clock +2.5 s at 3 s (by hand), 8 s", r)
    f, m = r["facts"], r["metrics"]
    check_bounds(r)
    check_exit(f["rcs"]["slave"], m, fm.SLAVE_EXIT_HELD)
    assert f["rcs"]["operator"] == 0 and f["rcs"]["channel"] == 0, f["rcs"]
    steps = [e for e in f["slave_clock_events"] if e["kind"] == "wall_clock_step"]
    assert len(steps) == 1 and abs(float(steps[0]["detail"].split()[0]) - step) < 0.05, steps
    assert f["slave_timing"]["ticks"] == duration / TS  # no stall: every tick ran
    # No burst, no stall where the step acts (the ticks around the one that saw it): the 2 Ts.
    assert f["period_error_at_step_max_ms"] < 2e3 * TS, f
    # Over the whole run NOT the 2 Ts: the slave under libfaketime misses deadlines by 84-161 ms
    # on this loaded 2-core machine with or without a step (measured, stalls spread over the run; see
    # fault_matrix.CLOCK_SLAVE_ARGS); a ticker that followed the wall clock would burst or stall 2.5 s.
    assert f["slave_timing"]["period_error_ms"]["max"] < 500.0, f["slave_timing"]
    for role in ("slave", "operator"):  # no lasting open loop
        assert m["time_in_state_s"][role]["HOLD"] < 1.0, m["time_in_state_s"]
    print(f"slave period error: max {f['period_error_run_max_ms']:.1f} ms at tick {f['period_error_run_max_tick']} "
          f"(step seen at tick {f['step_tick']}: {f['period_error_at_step_max_ms']:.1f} ms there, "
          f"{f['period_error_2s_after_step_max_ms']:.1f} ms within 2 s); max |x_s - teleop sim| {m['diff_vs_sim_m']:.3g} m")
    # step-indexed mailbox: the slave's own loop is exact; what differs comes from the channel, which
    # schedules sm from the slave's (stepped) stamps until its clock estimate re-bases
    assert m["diff_vs_sim_m"] < 0.05, m["diff_vs_sim_m"]
