"""1 kHz (issue 9, item 3; docs/one-khz.md): the matrix-free pole computation, the two 1 kHz
scenarios offline, and a short distributed lan-1khz run."""

import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from teleop.shared.core.metrics import tracking_metrics
from teleop.shared.core.models import DiscreteMech
from teleop.shared.core.scenario import builtin, load
from teleop.shared.core.sim import (
    DENSE_MAX,
    Loop,
    check_stability,
    closed_loop_matrix,
    leading_poles,
    simulate,
)


def _rho(p: np.ndarray) -> float:
    return float(np.max(np.abs(p)))


def test_matrix_free_spectral_radius_equals_the_dense_one_on_paper1():
    scen = builtin()["paper-1"]
    dense = np.linalg.eigvals(closed_loop_matrix(scen))
    top = np.sort(np.abs(dense))[::-1]
    for steps in (1, 3):  # A itself (one loop step per matvec) and A^3
        p = leading_poles(scen, k=6, steps=steps)
        assert _rho(p) == pytest.approx(top[0], abs=1e-8)
        np.testing.assert_allclose(np.abs(p), top[:6], atol=1e-8)
        # the poles themselves, not only their magnitudes: every one is a dense pole
        for z in p:
            assert np.min(np.abs(dense - z)) < 1e-6


def test_the_start_up_check_is_matrix_free_at_d_1000_and_finds_the_slave_pole():
    scen = load("paper-1-1khz")
    assert scen.dgpc.d == 1000 and Loop(scen).pack().size > DENSE_MAX
    poles = check_stability(scen)  # would refuse an unstable tuning
    assert 1 <= len(poles) <= 10  # the leading ones only
    # The internal model structure keeps the plant's own poles: the nominal loop's spectral radius is
    # the global slave's slowest pole, exp(s Ts) with s = -0.3456 1/s (0.98287 at 20 Hz, paper-1).
    slave = np.abs(np.linalg.eigvals(DiscreteMech.from_params(scen.model.global_slave, scen.Ts).Ad)).max()
    assert _rho(poles) == pytest.approx(slave, abs=1e-9)
    p1 = _rho(np.linalg.eigvals(closed_loop_matrix(builtin()["paper-1"])))
    assert np.log(_rho(poles)) / scen.Ts == pytest.approx(np.log(p1) / 0.05, rel=1e-3)  # same 1/s


def test_lan_1khz_is_stable():
    poles = check_stability(load("lan-1khz"))  # d = 20: a state of 344, the dense map
    assert len(poles) > 100 and _rho(poles) < 1  # all of them


@pytest.fixture(scope="module")
def offline():
    out = {}
    for name, duration in (("paper-1", 60.0), ("paper-1-1khz", 60.0), ("lan-1khz", 40.0)):
        scen = replace(load(name), duration=duration)
        res = simulate(scen, check=False, poles=False)
        m = tracking_metrics(res.traces, scen.plant, scen.Ts, scen.samples(scen.delay_ms))
        m["floor_ratio"] = m["rms_error_m"] / m["prediction_floor_rms_m"]
        m["max_abs_u_s_N"] = float(np.max(np.abs(res.traces["u_s"])))
        m["max_du_s_N_per_s"] = float(np.max(np.abs(np.diff(res.traces["u_s"])))) / scen.Ts
        m["saturated"] = int(np.sum(res.traces["saturated"]))
        out[name] = m
    return out


def test_paper_1_at_1_khz_behaves_like_paper_1(offline):
    a, b = offline["paper-1"], offline["paper-1-1khz"]
    # measured: floor ratio 1.48 (20 Hz) and 1.53 (1 kHz), RMS 37.2 and 36.3 mm (docs/one-khz.md)
    assert 1.3 < b["floor_ratio"] < 1.7
    assert b["floor_ratio"] == pytest.approx(a["floor_ratio"], rel=0.1)
    assert b["rms_error_m"] == pytest.approx(a["rms_error_m"], rel=0.1)
    assert b["max_abs_u_s_N"] == pytest.approx(a["max_abs_u_s_N"], rel=0.1)
    assert b["saturated"] == 0 and b["max_du_s_N_per_s"] < 0.5 * 40.0  # the actuator limits never act


def test_lan_1khz_tracks_far_below_the_lag(offline):
    m = offline["lan-1khz"]
    # the floor (x_m predicted 20 ms ahead, F_h held) is ~0.3 um, so its ratio says nothing (~700):
    # what bounds the error here is the tracking poles (12.7 rad/s), not the prediction
    assert m["prediction_floor_rms_m"] < 1e-5
    assert m["rms_error_m"] < 0.1 * m["rms_lag_m"] and m["rms_error_m"] < 5e-4
    assert m["saturated"] == 0


@pytest.mark.parametrize("name", ["lan-1khz", "paper-1-1khz"])
def test_the_1khz_channel_leaves_a_transport_margin_that_changes_nothing_in_the_loop(name):
    """The 1 kHz built-ins' channel emulates h - 10 ms (room for the processes' own transport); the
    playout still releases at h, so the loop through the channel model (samples 10 ms early, waiting
    in the mailbox) is the loop of constant delay lines, to the last bit."""
    from teleop.shared.core.impairments import load_channel_config

    scen = replace(builtin()[name], duration=1.5)
    assert scen.transport_margin == 0.01
    assert scen.channel_delays == pytest.approx((scen.delay_ms - 0.01, scen.delay_sm - 0.01))
    assert builtin()["paper-1"].channel_delays == (1.0, 1.0)  # 20 Hz: the channel emulates h exactly
    ch = load_channel_config(None, *scen.channel_delays)
    assert ch["ms"].delay_s == pytest.approx(scen.delay_ms - 0.01)
    plain = simulate(scen, check=False, poles=False).traces
    through = simulate(scen, check=False, poles=False, channel=ch).traces
    moving = float(np.max(np.abs(plain["x_m"])))
    assert moving > 1e-4  # the master moves within the run, so the comparison means something
    for key in ("x_s", "u_s", "x_m", "F_e_felt"):
        np.testing.assert_array_equal(through[key], plain[key])


def test_short_distributed_lan_1khz_run(tmp_path):
    """3 s at 1 kHz through the channel with --realtime, the samples direct between the processes
    (`--links auto`), operator and slave on a core each (`--pin auto`), the channel 10 ms below h
    (`transport_margin`). On the idle 2-core machine such runs have had 0 late and period error p99
    0.16-0.23 ms (docs/one-khz.md, "Pinning"); the bounds below are generous because the machine may be
    loaded. What must hold: every tick runs, every step is accounted for, any late sample is concealed
    with the command bounded by the actuator limit, the loops keep their period, and a run with
    nothing late is exact against `teleop sim`."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "teleop.shared.cli", "run", "--scenario", "lan-1khz", "--duration", "3",
           "--out", str(out), "--quiet", "--allow-hold", "--realtime"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=150, check=False)
    assert (out / "summary.json").exists(), r.stdout + r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert r.returncode == 0, r.stdout + r.stderr
    assert s["steps"] == 3000 and s["links"] == "direct"
    if len(os.sched_getaffinity(0)) >= 2:  # --pin auto: what was planned is what each process got
        assert set(s["cpus"]) >= {"operator", "slave"} and s["cpus"]["operator"] != s["cpus"]["slave"]
        for role, cpus in s["cpus"].items():
            assert s["realtime"][role]["cpus"]["cpus"] == cpus and "error" not in s["realtime"][role]["cpus"]
    bad = {}
    for d in ("ms", "sm"):
        x = s[d]
        assert x["consumed"] == x["released"] + x["late"] + x["lost"], (d, x)
        bad[d] = x["late"] + x["lost"]
        assert bad[d] < 0.3 * x["consumed"], (d, x["late"], x["lost"], s["loops"])
    if bad["ms"] == bad["sm"] == 0:
        assert s["max_abs_diff_vs_sim_m"] <= 1e-9, s["max_abs_diff_vs_sim_m"]
    assert s["max_abs_u_s_N"] <= 10.0 + 1e-9  # ActuatorLimits: concealment and holds stay bounded
    for role in ("operator", "slave"):
        assert s["loops"][role]["ticks"] == 3000
        if os.geteuid() == 0:  # SCHED_FIFO granted
            assert s["loops"][role]["period_error_ms"]["p99"] < 10.0, s["loops"][role]
    for role in ("operator", "slave", "channel"):  # the collector's pauses were recorded during the loop
        g = s["gc"][role]
        assert len(g["collections"]) == 3 and all(n >= 0 for n in g["collections"]), (role, g)
        assert all(t >= m >= 0 for t, m in zip(g["total_ms"], g["max_ms"])), (role, g)
        assert len(g["long"]) <= sum(g["collections"]) and g["t_from"] == "epoch", (role, g)
    st = s["machine_stalls"]  # metrics.coincident_stalls of the two loops' per-tick period errors
    assert st is not None and st["n"] >= len(st["events"]) and st["threshold_ms"] == 5.0, st
