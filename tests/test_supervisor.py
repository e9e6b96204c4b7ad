"""The supervisors of both ends (issue 7): the state machine on scripted presence sequences, the
bumpless master history, concealment, the hold law, actuator limits with anti-windup, the fault-free
run unchanged, the offline link against the impairment model itself, a fast subset of the gap sweep
(the full one is `teleop bench --gaps`), the operator's felt-force fade and the scenario TOML tables."""

from dataclasses import replace

import numpy as np
import pytest
from teleop.shared.commands.faultsweep import _gap_channel
from teleop.shared.core.conceal import MasterConcealer
from teleop.shared.core.dgpc import DGPC, NO_LIMITS, ActuatorLimits, DGPCDesign
from teleop.shared.core.impairments import Impairment, ImpairmentConfig, LossConfig
from teleop.shared.core.link import ImpairedLink
from teleop.shared.core.metrics import rms
from teleop.shared.core.models import DiscreteMech, environment_force
from teleop.shared.core.scenario import builtin, from_toml
from teleop.shared.core.sim import SlavePlant, closed_loop_matrix, closed_loop_poles, simulate
from teleop.shared.core.supervisor import (
    CONCEALING,
    HOLD,
    RESUMING,
    STATE_CODE,
    TRACKING,
    HoldLaw,
    LinkSupervisor,
    OperatorSide,
    Rejoin,
    SupervisorConfig,
)

TS = 0.05


@pytest.fixture(scope="module")
def paper1():
    return builtin()["paper-1"]


@pytest.fixture(scope="module")
def ref(paper1):
    """The fault-free paper-1 run (constant delay lines, default limits and supervisor)."""
    return simulate(paper1, check=False, poles=False)


def _script(sup: LinkSupervisor, pattern: str, n0: int = 0, **kw) -> list[str]:
    """Feed a presence pattern ('1' = this tick's sample is there, '0' = missing)."""
    return [sup.update(n0 + i, c == "1", **kw) for i, c in enumerate(pattern)]


# ---- 1. the state machine ---------------------------------------------------------------------------

def test_state_machine_scripted_sequence():
    sup = LinkSupervisor(SupervisorConfig(), TS, "slave")  # max_conceal 3, resume_samples 3
    pattern = "11111" + "000" + "1" + "0000000" + "11011" + "1" + "11" + "0" + "1"
    states = _script(sup, pattern)
    T, C, H, R = TRACKING, CONCEALING, HOLD, RESUMING
    expect = ([T] * 5 + [C, C, C] + [T]          # 3 misses concealed, back to tracking on a sample
              + [C, C, C] + [H] * 4              # the 4th miss (max_conceal + 1) holds
              + [H, H, H, H, H]                  # '11011': no 3 in a row yet
              + [R]                              # the 3rd sample in a row leaves HOLD
              + [R, R] + [C] + [R])              # a miss while resuming conceals, then resumes again
    assert states == expect
    kinds = [(e["kind"], e["n"]) for e in sup.events]
    assert kinds == [("hold_entered", 12), ("hold_left", 21)]
    assert sup.events[0]["detail"].startswith("link_lost: 4 samples missing (last one at tick 8)")
    assert sup.events[0]["t_s"] == pytest.approx(12 * TS) and sup.events[0]["role"] == "slave"
    assert sup.events[1]["detail"].startswith("3 samples in a row")
    assert (sup.holds, sup.concealed) == (1, 3 + 3 + 1)
    sup.resume_done(len(pattern))
    assert sup.state == TRACKING and sup.events[-1]["kind"] == "resumed"
    s = sup.summary()
    assert s["time_in_state_s"][HOLD] == pytest.approx(9 * TS)
    assert s["time_in_state_s"][RESUMING] == pytest.approx(4 * TS)
    assert s["time_in_state_s"][CONCEALING] == pytest.approx(7 * TS)
    assert sum(s["time_in_state_s"].values()) == pytest.approx(len(pattern) * TS, abs=1e-12)


@pytest.mark.parametrize("max_conceal,resume", [(0, 1), (1, 2), (3, 3), (5, 3), (3, 7)])
def test_hold_at_miss_max_conceal_plus_one_and_leave_after_resume_samples(max_conceal, resume):
    cfg = SupervisorConfig(max_conceal=max_conceal, resume_samples=resume)
    sup = LinkSupervisor(cfg, TS, "slave")
    last = 9
    states = _script(sup, "1" * (last + 1) + "0" * 30)
    first_hold = states.index(HOLD)
    # within max_conceal + 1 periods of the last sample, and not earlier
    assert first_hold - last == max_conceal + 1
    assert set(states[last + 1 : first_hold]) <= {CONCEALING}
    assert set(states[first_hold:]) == {HOLD}
    # flapping samples (resume - 1 in a row, then a miss) never leave HOLD
    flap = _script(sup, ("1" * (resume - 1) + "0") * 4, n0=len(states))
    assert set(flap) == {HOLD}
    back = _script(sup, "1" * resume, n0=len(states) + len(flap))
    assert back == [HOLD] * (resume - 1) + [RESUMING]
    assert [e["kind"] for e in sup.events] == ["hold_entered", "hold_left"]
    assert sum(sup.summary()["time_in_state_s"].values()) == pytest.approx(
        (len(states) + len(flap) + len(back)) * TS)


def test_hold_reasons():
    # peer_lost: a dead peer holds at the first miss, whatever max_conceal
    sup = LinkSupervisor(SupervisorConfig(), TS, "operator")
    assert _script(sup, "111") + _script(sup, "0", n0=3, peer_alive=False) == [TRACKING] * 3 + [HOLD]
    assert sup.events[-1]["kind"] == "hold_entered" and sup.events[-1]["detail"].startswith("peer_lost")
    assert sup.events[-1]["role"] == "operator"
    # a live peer does not change the link_lost reason
    sup = LinkSupervisor(SupervisorConfig(), TS, "slave")
    _script(sup, "11110000", peer_alive=True)
    assert sup.events[-1]["detail"].startswith("link_lost")

    # delay_beyond_h: persistently late, i.e. at least resume_samples (3) late arrivals within
    # late_memory_s (2 s = 40 ticks) before the hold; one stall's single late sample is not enough
    for late_at, count, reason in ((53 - 40, 3, "delay_beyond_h"), (53 - 41, 3, "link_lost"),
                                   (53 - 40, 2, "link_lost")):
        sup = LinkSupervisor(SupervisorConfig(), TS, "slave")
        for n in range(50):
            sup.update(n, True)
            if n == late_at:
                sup.note_late(n, count)
        assert _script(sup, "0000", n0=50) == [CONCEALING] * 3 + [HOLD]
        assert sup.events[0]["n"] == 53
        assert sup.events[0]["detail"].startswith(reason), (late_at, sup.events)


def test_late_arrivals_during_a_hold_add_one_delay_beyond_h_event():
    sup = LinkSupervisor(SupervisorConfig(), TS, "slave")
    _script(sup, "11110000")
    assert [e["kind"] for e in sup.events] == ["hold_entered"]
    assert sup.events[0]["detail"].startswith("link_lost")
    for n in range(8, 20):  # every tick now sees a late arrival: one event, not one per tick
        sup.note_late(n)
        sup.update(n, False)
    # the third late arrival (n = 10) makes it persistent
    assert [(e["kind"], e["n"]) for e in sup.events] == [("hold_entered", 7), ("delay_beyond_h", 10)]
    assert sup.state == HOLD


def test_delay_beyond_h_is_reported_after_another_event_of_the_slave():
    """SlaveSide appends its own events (saturation) to the same list, e.g. when the hold law's entry
    command hits the rate limit on the hold's first tick; late arrivals seen later in that hold must
    still be reported. (Fails on 3538f3c: LinkSupervisor.update looks only at events[-1].)"""
    sup = LinkSupervisor(SupervisorConfig(), TS, "slave")
    _script(sup, "11110000")
    sup.events.append({"t_s": 7 * TS, "n": 7, "role": "slave", "kind": "saturation", "detail": "..."})
    for n in range(8, 20):
        sup.note_late(n)
        sup.update(n, False)
    assert [(e["kind"], e["n"]) for e in sup.events] == [
        ("hold_entered", 7), ("saturation", 7), ("delay_beyond_h", 10)]


def test_disabled_supervisor_never_holds():
    sup = LinkSupervisor(SupervisorConfig(enabled=False), TS, "slave")
    states = _script(sup, "11" + "0" * 200 + "1" + "0" * 50, peer_alive=False)
    assert HOLD not in states and set(states) == {TRACKING, CONCEALING}
    assert states.count(CONCEALING) == 250
    assert sup.holds == 0 and sup.events == []


@pytest.mark.parametrize("field,value", [
    ("enabled", "yes"), ("max_conceal", -1), ("max_conceal", 2.5), ("max_conceal", True),
    ("resume_samples", 0), ("resume_samples", 1.0), ("hold_omega", 0.0), ("hold_omega", float("nan")),
    ("resume_R_factor", -1.0), ("resume_gain_s", float("inf")), ("resume_u_budget_N", "4"),
    ("felt_ramp_s", 0), ("late_memory_s", -2.0), ("rejoin_tau_s", -1.0), ("rejoin_tau_s", float("nan")),
])
def test_supervisor_config_refuses_bad_values(field, value):
    cfg = replace(SupervisorConfig(), **{field: value})
    with pytest.raises(ValueError, match=rf"invalid \[supervisor\]: {field} = "):
        cfg.validate()
    with pytest.raises(ValueError, match=field):
        LinkSupervisor(cfg, TS, "slave")


def test_supervisor_config_names_every_bad_field():
    with pytest.raises(ValueError) as ei:
        SupervisorConfig(max_conceal=-1, felt_ramp_s=0.0).validate()
    assert "max_conceal" in str(ei.value) and "felt_ramp_s" in str(ei.value)
    SupervisorConfig().validate()
    SupervisorConfig(max_conceal=0, resume_samples=1, hold_omega=10).validate()


# ---- 2. master history rebuilt from each sample's state ----------------------------------------------

def _feed(ctrl: DGPC, tr: dict, d: int, n: int):
    """Give the controller the inputs the loop gave it at tick n (constant delay lines)."""
    k = n - d
    ms = ((tr["x_m"][k], tr["v_m"][k], tr["F_h"][k - 1], tr["F_e_felt"][k - 1]) if k >= 1
          else (0.0, 0.0, 0.0, 0.0))
    return ctrl.step(*ms, tr["x_s"][n], tr["F_e"][n])


def test_rebuilt_history_changes_nothing_on_a_nominal_run(paper1, ref):
    tr, d = ref.traces, paper1.dgpc.d
    design = DGPCDesign(paper1.dgpc, paper1.model)
    rebuilt, pushed = DGPC(design, paper1.limits, True), DGPC(design, paper1.limits, False)
    u_r, u_p, p_r, p_p = [], [], [], []
    for n in range(paper1.steps):
        a, b = _feed(rebuilt, tr, d, n), _feed(pushed, tr, d, n)
        u_r.append(a.u_s)
        u_p.append(b.u_s)
        p_r.append(a.x_m_pred)
        p_p.append(b.x_m_pred)
    np.testing.assert_allclose(u_r, u_p, rtol=0, atol=1e-9)
    np.testing.assert_allclose(p_r, p_p, rtol=0, atol=1e-9)
    # and both are the loop's own command (an independent replay of the simulator's controller)
    np.testing.assert_allclose(u_r, tr["u_s"], rtol=0, atol=1e-9)
    assert np.abs(tr["u_s"]).max() > 3.0  # not a trivially quiet run


@pytest.mark.parametrize("t0", [10.0, 16.0])
def test_one_real_sample_after_a_gap_predicts_as_if_nothing_was_lost(paper1, ref, t0):
    """x_m_pred one tick after L concealed samples equals the fault-free one (it depends on that sample
    alone). Measured: 0.0 m for L = 1, 2, 3 (bit-identical); the pushed history (design before the
    supervisor) is off by 1.3 / 6.4 / 19 mm at t0 = 10 s."""
    d, i0 = paper1.dgpc.d, round(t0 / paper1.Ts)
    legacy = replace(paper1, supervisor=SupervisorConfig(enabled=False))
    for L in (1, 2, 3):
        r = simulate(paper1, check=False, poles=False, channel=_gap_channel(paper1, "ms", L, t0))
        concealed = np.flatnonzero(r.traces["concealed"])
        assert concealed.tolist() == list(range(i0 + 1 + d, i0 + L + 1 + d))  # exactly L samples lost
        n_after = i0 + L + d + 1
        diff = abs(r.traces["x_m_pred"][n_after] - ref.traces["x_m_pred"][n_after])
        assert diff < 1e-3, (L, diff)
        assert diff < 1e-12, (L, diff)  # stronger: nothing of the gap reaches this prediction
        assert r.supervisor["slave"]["holds"] == 0
        if t0 == 10.0:  # the check has teeth: the pushed history is wrong there by more than 1 mm
            rl = simulate(legacy, check=False, poles=False, channel=_gap_channel(legacy, "ms", L, t0))
            assert abs(rl.traces["x_m_pred"][n_after] - ref.traces["x_m_pred"][n_after]) > 1e-3


# ---- 3. concealment ---------------------------------------------------------------------------------

def test_master_concealer_continues_the_operator_force_trend(paper1):
    c = MasterConcealer(paper1.model, TS)
    c.use(np.array([0.10, 0.20, 1.0, 0.01]))
    s2 = np.array([0.11, 0.21, 1.2, 0.02])
    c.use(s2)
    felt = 0.03
    out = c.conceal(felt)
    assert out[2] == pytest.approx(1.4, abs=1e-12)
    assert out[3] == felt
    master = DiscreteMech.from_params(paper1.model.master, TS)
    np.testing.assert_allclose(out[:2], master.step(s2[:2], 1.4 - felt), rtol=0, atol=1e-15)
    # the trend is kept over further concealed samples, and a real sample replaces it
    out2 = c.conceal(felt)
    assert out2[2] == pytest.approx(1.6, abs=1e-12)
    np.testing.assert_allclose(out2[:2], master.step(out[:2], 1.6 - felt), rtol=0, atol=1e-15)
    assert c.concealed == 2
    c.use(np.array([0.2, 0.0, 1.0, 0.0]))
    assert c.conceal(0.0)[2] == pytest.approx(1.0 + (1.0 - 1.6), abs=1e-12)


# ---- 4. the hold law --------------------------------------------------------------------------------

def _hold_run(plant_params, model_params, x0=0.3, v0=0.8, omega=2.5, steps=200):
    p = SlavePlant(plant_params, TS)
    p.X = np.array([x0, v0])
    law = HoldLaw.at_entry(x0, v0, omega, model_params)
    xs, us = [x0], []
    for _ in range(steps):
        u = law.command(p.X[0], p.X[1])
        us.append(u)
        p.step(u)
        xs.append(p.X[0])
    return law, np.array(xs), np.array(us)


def test_hold_law_brakes_without_overshoot_and_bounded(paper1):
    model = paper1.model
    omega = 2.5
    law, xs, us = _hold_run(model, model, omega=omega)
    x_star = 0.3 + 0.8 / omega
    assert law.x_star == pytest.approx(x_star)
    e = xs - x_star
    assert np.all(e <= 0.0)                       # never past x*
    assert np.all(np.diff(np.abs(e)) <= 1e-15)    # |x - x*| decays monotonically
    assert abs(e[-1]) < 1e-3 and abs(e[-1]) < 1e-8
    # the continuous law makes x - x* = -(v0/omega) exp(-omega t); sampled with ZOH, close to it
    # (measured: 3.4 mm at most, 0.35 s after the entry)
    t = np.arange(len(xs)) * TS
    np.testing.assert_allclose(e, -(0.8 / omega) * np.exp(-omega * t), atol=5e-3)
    gs = model.global_slave
    bound = (gs.M * omega - gs.B) * 0.8 + gs.K * abs(x_star)
    assert np.abs(us).max() <= bound + 1e-9
    assert us[0] == pytest.approx(-(gs.M * omega - gs.B) * 0.8 + gs.K * 0.3)  # the entry command
    assert us[-1] == pytest.approx(gs.K * x_star, abs=1e-6)  # holding against the stiffness


@pytest.mark.parametrize("mass,damping", [(1.5, 1.5), (1.5, 1.0), (0.5, 0.5)])
def test_hold_law_is_robust_to_model_error(paper1, mass, damping):
    """True slave mass +50 % (measured overshoot 8 mm with damping +50 %, 22 mm with nominal damping)."""
    law, xs, _ = _hold_run(paper1.model.scaled_slave(mass, damping), paper1.model)
    assert abs(xs[-1] - law.x_star) < 1e-3
    assert np.abs(xs - law.x_star)[100:].max() < 1e-3  # settled after 5 s
    assert xs.max() - law.x_star < 0.03


# ---- 5. actuator limits and anti-windup -------------------------------------------------------------

def test_actuator_limits_apply_exactly():
    lim = ActuatorLimits(u_max_N=10.0, du_max_N_per_s=40.0)  # 2 N per period at Ts = 0.05
    assert lim.apply(1.0, 0.0, TS) == (1.0, False)
    assert lim.apply(2.0, 0.0, TS) == (2.0, False)
    assert lim.apply(5.0, 0.0, TS) == (2.0, True)
    assert lim.apply(-5.0, 1.0, TS) == (-1.0, True)
    assert lim.apply(12.0, 9.5, TS) == (10.0, True)    # magnitude after rate
    assert lim.apply(-12.0, -9.0, TS) == (-10.0, True)
    assert lim.apply(9.0, 10.0, TS) == (9.0, False)
    assert ActuatorLimits(u_max_N=1.0, du_max_N_per_s=None).apply(-50.0, 0.0, TS) == (-1.0, True)
    assert ActuatorLimits(u_max_N=None, du_max_N_per_s=1.0).apply(50.0, 3.0, TS) == (3.05, True)
    assert NO_LIMITS.apply(1e6, -1e6, TS) == (1e6, False)
    for bad in (ActuatorLimits(u_max_N=0.0), ActuatorLimits(du_max_N_per_s=-1.0),
                ActuatorLimits(u_max_N=float("inf")), ActuatorLimits(u_max_N=True)):
        with pytest.raises(ValueError, match=r"limits\.(u_max_N|du_max_N_per_s) = "):
            bad.validate()


class _HiddenLimits(ActuatorLimits):
    """Clips like the real limits but reports that nothing acted: no anti-windup (negative control)."""

    def apply(self, u, u_prev, Ts):
        return super().apply(u, u_prev, Ts)[0], False


@pytest.mark.parametrize("u_max,du_max", [(1.0, 40.0), (10.0, 2.0), (1.0, 2.0)])
def test_anti_windup_keeps_the_internal_model_on_the_applied_command(paper1, u_max, du_max):
    scen = replace(paper1, limits=ActuatorLimits(u_max, du_max))
    r = simulate(scen, check=False, poles=False)
    tr = r.traces
    u = tr["u_s"]
    assert np.abs(tr["e"]).max() < 1e-9  # true plant = model: e = x_s - y_hat stays 0
    assert np.abs(u).max() <= u_max + 1e-12
    assert np.abs(np.diff(np.concatenate([[0.0], u]))).max() <= du_max * TS + 1e-12
    sat = int(tr["saturated"].sum())
    assert sat > 100 and r.supervisor["slave"]["saturated_steps"] == sat  # the limits really act
    assert r.supervisor["slave"]["events"][0]["kind"] == "saturation"
    assert np.all(tr["state"] == STATE_CODE[TRACKING])
    # independent: the nominal sampled slave driven by the applied command is the recorded x_s
    slave = DiscreteMech.from_params(paper1.model.global_slave, TS)
    X, xs = np.zeros(2), []
    for un in u:
        xs.append(X[0])
        X = slave.step(X, un)
    np.testing.assert_allclose(xs, tr["x_s"], rtol=0, atol=1e-12)


def test_without_anti_windup_the_model_drifts(paper1):
    """The same run with limits that hide their action: the internal model follows the unclipped
    command and e grows, so the test above can fail."""
    scen = replace(paper1, limits=_HiddenLimits(1.0, 40.0))
    r = simulate(scen, check=False, poles=False)
    assert np.abs(r.traces["e"]).max() > 1e-3


# ---- 6. the fault-free run is the paper's -----------------------------------------------------------

def test_fault_free_paper1_unchanged(paper1, ref):
    tr = ref.traces
    assert round(rms(tr["error"]), 4) == 0.0456
    assert rms(tr["error"]) == pytest.approx(0.045607, abs=1e-6)
    assert np.all(tr["state"] == STATE_CODE[TRACKING]) and np.all(tr["op_state"] == STATE_CODE[TRACKING])
    assert not tr["concealed"].any() and not tr["op_concealed"].any() and not tr["saturated"].any()
    sup = ref.supervisor
    for side in ("slave", "operator"):
        assert sup[side]["events"] == [] and sup[side]["holds"] == 0
        assert sup[side]["time_in_state_s"][TRACKING] == pytest.approx(paper1.duration)
    assert np.abs(tr["u_s"]).max() == pytest.approx(3.897, abs=1e-3)
    # the limits never act: the run without limits is the same to rounding
    free = simulate(replace(paper1, limits=NO_LIMITS), check=False, poles=False)
    np.testing.assert_allclose(free.traces["x_s"], tr["x_s"], rtol=0, atol=1e-12)


def test_closed_loop_poles_do_not_see_the_limits(paper1):
    tight = replace(paper1, limits=ActuatorLimits(0.01, 0.01))
    A0, A1 = closed_loop_matrix(paper1), closed_loop_matrix(tight)
    np.testing.assert_array_equal(A0, A1)
    p = closed_loop_poles(tight)
    assert np.sort_complex(p) == pytest.approx(np.sort_complex(closed_loop_poles(paper1)), abs=1e-12)
    assert 0.95 < np.abs(p).max() < 0.99


# ---- 7. the offline link is the channel's impairment model ------------------------------------------

def _drive_link(link: ImpairedLink, d: int, N: int):
    """The loop's order: at tick n the receiver takes the sample of state n - d, the sender puts n + 1."""
    missing, late = [], {}
    for n in range(N):
        k = n - d
        if k > 0:
            got, n_late = link.get(k)
            if got is None:
                missing.append(k)
            else:
                assert got[0] == k  # the payload of state k
            if n_late:
                late[k] = n_late
        link.put(n + 1, np.array([n + 1, 0.0, 0.0, 0.0]))
    return missing, late


@pytest.mark.parametrize("loss,delay", [
    (LossConfig(kind="bernoulli", p=0.3), 1.0),
    (LossConfig(kind="gilbert_elliott", p_gb=0.05, p_bg=0.2), 0.6),
])
def test_impaired_link_loses_exactly_what_the_impairment_model_drops(loss, delay):
    cfg = ImpairmentConfig(delay_s=delay, loss=loss)
    d, N = 20, 600
    missing, late = _drive_link(ImpairedLink(cfg, 3, d, TS), d, N)
    imp = Impairment(cfg, 3)
    dropped = [k for k in range(1, N - d) if imp.process(k, (k - 1) * TS, (k - 1) * TS) == []]
    assert missing == dropped
    assert 0.05 * N < len(dropped) < 0.5 * N and late == {}


def test_simulate_conceals_exactly_the_dropped_samples(paper1):
    cfg = ImpairmentConfig(delay_s=1.0, loss=LossConfig(kind="bernoulli", p=0.3))
    scen = replace(paper1, duration=10.0)
    r = simulate(scen, check=False, poles=False, seed=3,
                 channel={"ms": cfg, "sm": ImpairmentConfig(delay_s=1.0)})
    d = scen.dgpc.d
    imp = Impairment(cfg, 3)  # ms is seeded with the seed itself (sm with seed + 1)
    dropped = {k for k in range(1, scen.steps) if imp.process(k, (k - 1) * TS, (k - 1) * TS) == []}
    concealed = {n - d for n in np.flatnonzero(r.traces["concealed"])}
    assert concealed == {k for k in dropped if k + d < scen.steps}
    assert not r.traces["op_concealed"].any()
    assert r.links["ms"]["missing"] == len(concealed) and r.links["sm"]["missing"] == 0


def test_a_sample_later_than_d_plus_one_periods_is_missing_then_counted_late(tmp_path):
    delays = [1.0] * 60
    delays[10] = 1.23   # arrives at 9 Ts + 1.23 = 1.68 s, its tick (10 + 20) Ts = 1.5 s: missing
    delays[20] = 1.04   # arrives at 1.99 s, tick 2.0 s: in time
    trace = tmp_path / "delays.txt"
    trace.write_text("delay_s\n" + "\n".join(str(x) for x in delays) + "\n")
    cfg = ImpairmentConfig(trace_file=str(trace))
    d = 20
    link = ImpairedLink(cfg, 3, d, TS)
    missing, late = _drive_link(link, d, 55)
    assert missing == [10]
    assert late == {14: 1}   # first tick at or after its arrival: (14 + 20) Ts = 1.7 s >= 1.68 s
    st = link.stats()
    assert (st["missing"], st["late_arrivals"], st["taken"]) == (1, 1, 34 - 1)


def test_delay_rising_beyond_h_holds_and_says_so(tmp_path, paper1):
    scen = replace(paper1, duration=20.0)
    delays = [1.0] * 200 + [2.0] * 300  # from sample 200 on, every sample is 1 s late
    trace = tmp_path / "rise.txt"
    trace.write_text("\n".join(str(x) for x in delays) + "\n")
    r = simulate(scen, check=False, poles=False,
                 channel={"ms": ImpairmentConfig(trace_file=str(trace)), "sm": ImpairmentConfig(delay_s=1.0)})
    ev = r.supervisor["slave"]["events"]
    kinds = [(e["kind"], e["n"]) for e in ev if e["kind"] != "saturation"]
    # last sample in time: state 199 at tick 219; hold at the 4th miss; the first late one (sent at
    # 9.95 s, arrives at 11.95 s) is seen at tick 239, the third (persistently late) at tick 241
    assert kinds == [("hold_entered", 223), ("delay_beyond_h", 241)]
    assert r.traces["state"][-1] == STATE_CODE[HOLD]
    assert r.links["ms"]["late_arrivals"] > 100


# ---- 8. a fast subset of the gap sweep (the full one: teleop bench --gaps) --------------------------

GAP_LS = (1, 3, 10, 40)
GAP_T0S = (5.0, 10.0, 16.0)


@pytest.fixture(scope="module")
def bounds(ref):
    tr = ref.traces
    return {"u": float(np.abs(tr["u_s"]).max()), "felt": float(np.abs(tr["F_e_felt"]).max()),
            "lo": float(tr["x_s"].min()), "hi": float(tr["x_s"].max())}


def _segments(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of the runs of True."""
    idx = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    return list(zip(idx[::2], idx[1::2], strict=True))


def _hold_displacement_after(tr: dict, settle_ticks: int) -> list[float]:
    """Per hold: how far x_s moves from settle_ticks after the hold began to the end of the hold."""
    out = []
    for a, b in _segments(tr["state"] == STATE_CODE[HOLD]):
        if b - a > settle_ticks:
            x = tr["x_s"][a + settle_ticks : b + 1]  # b: the state the last hold command led to
            out.append(float(x.max() - x.min()))
    return out


@pytest.mark.parametrize("L", GAP_LS)
def test_master_to_slave_gaps_stay_bounded(paper1, bounds, L):
    d, Ts = paper1.dgpc.d, paper1.Ts
    failures = []
    for t0 in GAP_T0S:
        i0 = round(t0 / Ts)
        r = simulate(paper1, check=False, poles=False, channel=_gap_channel(paper1, "ms", L, t0))
        tr = r.traces
        max_u = float(np.abs(tr["u_s"][i0:]).max())
        excess = max(0.0, tr["x_s"].max() - bounds["hi"], bounds["lo"] - tr["x_s"].min())
        assert max_u <= 1.5 * bounds["u"], (t0, max_u)
        assert excess <= 0.05, (t0, excess)
        holds = _segments(tr["state"] == STATE_CODE[HOLD])
        if L > paper1.supervisor.max_conceal:
            # hold at the (max_conceal + 1)th miss; the last sample was used at tick i0 + d
            assert [a for a, _ in holds] == [i0 + d + paper1.supervisor.max_conceal + 1]
        else:
            assert holds == []
        if L >= 10:
            assert all(x <= 0.01 for x in _hold_displacement_after(tr, round(2.0 / Ts))), t0
        if tr["state"][-1] != STATE_CODE[TRACKING]:
            last = np.flatnonzero(tr["state"] != STATE_CODE[TRACKING]).max()
            failures.append(f"t0 = {t0}: still {r.supervisor['slave']['state']} at the end "
                            f"(not TRACKING from {(last + 1) * Ts:.2f} s on)")
    assert not failures, "; ".join(failures)


def test_long_master_to_slave_gap_holds_still(paper1):
    """L = 100 (5 s): the window 'in HOLD after its first 2 s' is empty for L <= 40 (the hold lasts
    L - 1 ticks), so the 1 cm displacement bound is checked here, where it is 3 s long.
    Measured: 0.009 / 0.80 / 0.11 mm for t0 = 5 / 10 / 16 s."""
    Ts = paper1.Ts
    for t0 in GAP_T0S:
        r = simulate(paper1, check=False, poles=False, channel=_gap_channel(paper1, "ms", 100, t0))
        disp = _hold_displacement_after(r.traces, round(2.0 / Ts))
        assert len(disp) == 1 and disp[0] <= 0.01, (t0, disp)
        holds = _segments(r.traces["state"] == STATE_CODE[HOLD])
        assert [b - a for a, b in holds] == [99]


def test_rejoin_tau_shrinks_the_offset_by_exp_minus_ts_over_tau_on_top_of_the_master(paper1):
    """rejoin_tau_s: delta(n+1) = exp(-Ts / tau) A_m delta(n), against the matrix power computed here."""
    master = MasterConcealer(paper1.model, TS).model
    A = np.asarray(master.Ad)
    r0 = Rejoin.plan(0, 0.3, -0.5, master, 6)
    r1 = Rejoin.plan(0, 0.3, -0.5, master, 6, shrink=np.exp(-TS / 2.0))
    d0 = r0.delta.copy()
    for _ in range(40):
        r0.advance()
        r1.advance()
    np.testing.assert_allclose(r0.delta, np.linalg.matrix_power(A, 40) @ d0, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(r1.delta, np.exp(-40 * TS / 2.0) * r0.delta, rtol=1e-12, atol=1e-15)
    # at the start both put the reference on the slave: A^d delta0 = the offset asked for
    np.testing.assert_allclose(np.linalg.matrix_power(A, 6) @ d0, [0.3, -0.5], atol=1e-12)


def test_rejoin_tau_shortens_the_resume_after_a_gap_within_the_limits(paper1):
    """A 1 s master->slave gap at 10 s (fast motion): the default rejoin decays with the master's own
    poles (RESUMING 13.25 s measured), rejoin_tau_s = 2 s in about half (6.85 s), with a lower tracking
    RMS from the gap on (0.095 vs 0.129 m); the actuator limits hold (|u_s| <= 10 N, |du_s| <= 2 N per
    period; max |u_s| 4.04 N in both, at 11.35 s as the resume begins)."""
    chan = _gap_channel(paper1, "ms", 20, 10.0)
    runs = {tau: simulate(replace(paper1, supervisor=replace(paper1.supervisor, rejoin_tau_s=tau)),
                          check=False, poles=False, channel=chan) for tau in (0.0, 2.0)}
    resuming = {tau: r.supervisor["slave"]["time_in_state_s"][RESUMING] for tau, r in runs.items()}
    err = {tau: rms(r.traces["error"][round(10.0 / TS):]) for tau, r in runs.items()}
    assert resuming[2.0] < 0.6 * resuming[0.0], resuming
    assert err[2.0] < 0.8 * err[0.0], err
    for r in runs.values():
        assert r.supervisor["slave"]["state"] == TRACKING
        assert np.abs(r.traces["u_s"]).max() <= 10.0 + 1e-9
        assert np.abs(np.diff(r.traces["u_s"])).max() <= 40.0 * TS + 1e-9


def test_the_design_before_the_supervisor_fails_these_bounds(paper1, bounds):
    """Negative control: without the supervisor a 10-sample gap blows the u_s bound."""
    legacy = replace(paper1, supervisor=SupervisorConfig(enabled=False))
    r = simulate(legacy, check=False, poles=False, channel=_gap_channel(legacy, "ms", 10, 10.0))
    assert np.abs(r.traces["u_s"][200:]).max() > 1.5 * bounds["u"]


@pytest.mark.parametrize("L", GAP_LS)
def test_slave_to_master_gaps_fade_the_felt_force(paper1, bounds, L):
    d, Ts, cfg = paper1.dgpc.d, paper1.Ts, paper1.supervisor
    fade_ticks = round(cfg.felt_ramp_s / Ts) + cfg.max_conceal + 1
    for t0 in GAP_T0S:
        i0 = round(t0 / Ts)
        r = simulate(paper1, check=False, poles=False, channel=_gap_channel(paper1, "sm", L, t0))
        tr = r.traces
        felt = tr["F_e_felt"]
        assert np.abs(felt[i0:]).max() <= 1.5 * bounds["felt"], t0
        assert np.abs(tr["u_s"][i0:]).max() <= 1.5 * bounds["u"], t0
        assert max(0.0, tr["x_s"].max() - bounds["hi"], bounds["lo"] - tr["x_s"].min()) <= 0.05, t0
        last = i0 + d  # the operator's last slave sample before the gap
        assert np.flatnonzero(tr["op_concealed"]).tolist() == list(range(last + 1, last + 1 + L))
        if L > fade_ticks:
            assert felt[last] != 0.0
            zero = np.flatnonzero(felt[last:] == 0.0)
            assert zero.size and zero[0] <= fade_ticks, (t0, zero[:1])
            # and it stays 0 until resume_samples samples are back
            assert np.all(felt[last + zero[0] : last + L + cfg.resume_samples] == 0.0)
        assert tr["op_state"][-1] == STATE_CODE[TRACKING] and tr["state"][-1] == STATE_CODE[TRACKING], t0
        assert r.supervisor["operator"]["holds"] == (1 if L > cfg.max_conceal else 0)


# ---- 9. the operator side ---------------------------------------------------------------------------

def test_operator_fades_the_felt_force_and_ramps_it_back(paper1):
    cfg = SupervisorConfig()  # max_conceal 3, resume_samples 3, felt_ramp_s 0.5 s = 10 periods
    env, gs = paper1.model.env, paper1.model.global_slave
    x = 0.5  # a slave at rest at x: u_s = K_se x holds it, so the concealed force is F_e itself
    F = environment_force(env, x, 0.0)
    sample = np.array([x, 0.0, F, gs.K * x])
    op = OperatorSide(paper1.model, TS, cfg)
    ramp = round(cfg.felt_ramp_s / TS)
    ticks = [op.tick(n, sample) for n in range(5)]
    assert all(t.F_e_felt == F and t.state == TRACKING for t in ticks)
    lost = [op.tick(n, None) for n in range(5, 5 + 3 + 20)]
    # 3 concealed ticks at the full (predicted) force
    assert [t.state for t in lost[:3]] == [CONCEALING] * 3
    np.testing.assert_allclose([t.F_e_felt for t in lost[:3]], F, rtol=1e-12)
    # HOLD from the 4th miss: a linear fade, exactly 0 within felt_ramp_s of the hold's start
    hold = lost[3:]
    assert all(t.state == HOLD for t in hold)
    gains = np.array([t.gain for t in hold])
    np.testing.assert_allclose(gains[:ramp], 1.0 - TS / cfg.felt_ramp_s * np.arange(1, ramp + 1), atol=1e-12)
    zero = [i for i, t in enumerate(hold) if t.F_e_felt == 0.0]
    assert zero and zero[0] <= ramp, zero[:1]
    assert all(t.F_e_felt == 0.0 for t in hold[zero[0]:])
    # samples back: still HOLD (and 0) until resume_samples in a row, then a ramp over felt_ramp_s
    n = 5 + len(lost)
    back = [op.tick(n + i, sample) for i in range(cfg.resume_samples + ramp + 3)]
    assert [t.state for t in back[: cfg.resume_samples - 1]] == [HOLD] * (cfg.resume_samples - 1)
    assert all(t.F_e_felt == 0.0 for t in back[: cfg.resume_samples - 1])
    up = back[cfg.resume_samples - 1 :]
    np.testing.assert_allclose([t.gain for t in up[:ramp]], TS / cfg.felt_ramp_s * np.arange(1, ramp + 1),
                               atol=1e-12)
    assert up[0].state == RESUMING
    # the felt force is back in full (and the operator tracks again) within felt_ramp_s of the resume
    full = [i for i, t in enumerate(up) if t.gain == 1.0 and t.state == TRACKING]
    assert full and full[0] <= ramp, full[:1]
    assert all(t.F_e_felt == F and t.state == TRACKING for t in up[full[0]:])
    kinds = [e["kind"] for e in op.summary()["events"]]
    assert kinds == ["hold_entered", "hold_left", "resumed"]


def test_operator_with_a_dead_slave_fades_at_once(paper1):
    op = OperatorSide(paper1.model, TS, SupervisorConfig())
    sample = np.array([0.2, 0.0, 0.02, 0.12])
    op.tick(0, sample)
    t = [op.tick(n, None, peer_alive=False) for n in range(1, 12)]
    assert all(x.state == HOLD for x in t)
    assert t[-1].F_e_felt == 0.0 and t[0].F_e_felt == pytest.approx(0.9 * 0.02)
    assert op.summary()["events"][0]["detail"].startswith("peer_lost")


# ---- 10. scenario TOML ------------------------------------------------------------------------------

def test_toml_limits_and_supervisor_tables(tmp_path):
    p = tmp_path / "safe.toml"
    p.write_text('base = "paper-1"\nduration = 12.0\n'
                 "[limits]\nu_max_N = 1.5\ndu_max_N_per_s = 20.0\n"
                 "[supervisor]\nmax_conceal = 5\nresume_samples = 2\nfelt_ramp_s = 0.25\nhold_omega = 4.0\n")
    s = from_toml(p)
    assert s.limits == ActuatorLimits(u_max_N=1.5, du_max_N_per_s=20.0)
    sc = s.supervisor
    assert (sc.max_conceal, sc.resume_samples, sc.felt_ramp_s, sc.hold_omega, sc.enabled) == (5, 2, 0.25, 4.0, True)
    assert sc.resume_gain_s == SupervisorConfig().resume_gain_s  # the rest stays at the defaults
    # and the loop uses them: the limit acts, and 5 missing samples are concealed, not held
    r = simulate(s, check=False, poles=False, channel=_gap_channel(s, "ms", 5, 4.0))
    assert np.abs(r.traces["u_s"]).max() == pytest.approx(1.5) and r.traces["saturated"].any()
    assert r.supervisor["slave"]["holds"] == 0 and r.traces["concealed"].sum() == 5


@pytest.mark.parametrize("body,msg", [
    ("[limits]\nu_maxN = 3.0\n", r"\[limits\]: unknown key\(s\) \['u_maxN'\]"),
    ("[supervisor]\nmax_concealed = 3\n", r"\[supervisor\]: unknown key\(s\) \['max_concealed'\]"),
    ("[limits]\nu_max_N = -1.0\n", r"limits\.u_max_N = -1\.0"),
    ("[limits]\ndu_max_N_per_s = \"fast\"\n", r"limits\.du_max_N_per_s = 'fast'"),
    ("[supervisor]\nmax_conceal = -2\n", r"invalid \[supervisor\]: max_conceal = -2"),
    ("[supervisor]\nenabled = \"no\"\n", r"enabled = 'no' must be true or false"),
    ("[supervisor]\nfelt_ramp_s = 0.0\n", r"felt_ramp_s = 0\.0 must be a number > 0"),
])
def test_toml_bad_limits_and_supervisor_refused(tmp_path, body, msg):
    p = tmp_path / "bad.toml"
    p.write_text(body)
    with pytest.raises(ValueError, match=msg):
        from_toml(p)
