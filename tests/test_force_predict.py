"""The optional operator-force predictor (issue 11, item 4): its estimator against a batch weighted
least-squares fit, the DGPC's master prediction with it against an independent state-space
propagation, the paper's held F_h as the default, and the effect on smooth and abrupt profiles."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from teleop.shared.commands.offline import metrics_of
from teleop.shared.core import dgpc, sim
from teleop.shared.core import force_predict as fp
from teleop.shared.core.forces import ForceProfile
from teleop.shared.core.scenario import Scenario, builtin, from_toml

BASE = builtin()["paper-1"]
LINEAR = fp.ForcePredictorConfig("linear", 0.5, 0.5)


def _run(scen: Scenario):
    res = sim.simulate(scen, poles=False)
    return res, metrics_of(res)


def test_trend_rls_equals_weighted_least_squares():
    rng = np.random.default_rng(3)
    y = np.cumsum(rng.normal(size=60))
    for lam in (0.3, 0.5, 0.9):
        r = fp.TrendRLS(lam)
        for k, v in enumerate(y):
            r.update(v)
            if k < 1:
                assert r.slope == 0.0  # one sample: no trend, F_h held
                continue
            x = np.arange(-k, 1, dtype=float)  # newest at 0
            w = np.sqrt(lam ** (-x))
            theta = np.linalg.lstsq(np.column_stack([np.ones_like(x), x]) * w[:, None], y[: k + 1] * w, rcond=None)[0]
            assert r.slope == pytest.approx(theta[1], rel=1e-9, abs=1e-12)
    line = fp.TrendRLS(0.5)
    for k in range(30):
        line.update(2.0 - 0.25 * k)
    assert line.slope == pytest.approx(-0.25, rel=1e-12)


def test_default_is_the_papers_held_force():
    assert Scenario("x").force_predictor.kind == "held"
    assert all(s.force_predictor == fp.ForcePredictorConfig() for s in builtin().values())
    ctrl = sim.make_controller(BASE)
    assert ctrl.c.force_prediction is None and ctrl.c._plain  # the paper's inlined fast step


def test_a_held_force_is_predicted_held():
    """A constant F_h has no trend: once the samples are constant the offsets of the master prediction
    vanish (the held-F_h DGPC), whatever came before."""
    P = fp.ForcePrediction(LINEAR, sim.make_controller(BASE).c.D)
    assert np.all(P.ramp[1:] > 0)
    for v in [0.0] * 5 + [0.7] * 60:  # the jump weighs lambda^60 = 1e-18 at the end
        off, now = P.step(v)
    assert np.max(np.abs(off)) < 1e-12 and abs(now) < 1e-12
    off, now = P.step(0.8)  # a rise of 0.1 N after a long hold
    assert P.slope > 0 and np.all(off > 0) and now > 0


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("placement", ["slave", "operator"])
def test_dgpc_prediction_equals_state_space_with_the_predicted_force(monkeypatch, fast, placement):
    """Nominally (e = 0) the DGPC's logged master prediction x_m_pred(n) is the predictor's floor
    prediction: the master propagated over d steps in state space under F_h(m0-1) + the extrapolated
    trend, by predicted_floor's own RLS. Both run-time paths, both placements (step, step_operator)."""
    monkeypatch.setattr(dgpc, "FAST", fast)
    scen = replace(BASE, duration=20.0, force_predictor=LINEAR, dgpc=replace(BASE.dgpc, placement=placement))
    res, _ = _run(scen)
    tr = res.traces
    d = scen.dgpc.d
    pred = fp.predicted_floor(tr["x_m"], tr["v_m"], tr["F_h"], tr["F_e_felt"], scen.plant, scen.Ts, d, LINEAR)
    assert np.max(np.abs(tr["x_m_pred"][d:] - pred[d:])) < 1e-9
    held = fp.predicted_floor(tr["x_m"], tr["v_m"], tr["F_h"], tr["F_e_felt"], scen.plant, scen.Ts, d,
                              fp.ForcePredictorConfig())
    assert np.max(np.abs(pred - held)) > 0.05  # the predicted force does move the prediction


def test_the_two_run_time_paths_agree_with_the_predictor(monkeypatch):
    scen = replace(BASE, duration=20.0, force_predictor=LINEAR)
    a, _ = _run(scen)
    monkeypatch.setattr(dgpc, "FAST", False)
    b, _ = _run(scen)
    assert np.max(np.abs(a.traces["u_s"] - b.traces["u_s"])) < 1e-9 * np.max(np.abs(b.traces["u_s"]))


def test_smooth_profiles_go_below_the_held_floor_abrupt_ones_pay():
    """paper and chirp (smooth): the run's RMS error falls below the held-F_h floor, the predictor's own
    floor is lower still; step (abrupt): the predictor's floor is above the held one and the linear loop's
    error grows."""
    for prof in ("paper", "chirp"):
        scen = replace(BASE, force=ForceProfile.named(prof))
        _, held = _run(scen)
        _, lin = _run(replace(scen, force_predictor=LINEAR))
        assert lin["prediction_floor_rms_m"] == pytest.approx(held["prediction_floor_rms_m"], rel=1e-12)
        assert lin["rms_error_m"] < held["prediction_floor_rms_m"] < held["rms_error_m"]
        assert lin["prediction_floor_predicted_rms_m"] < 0.7 * held["prediction_floor_rms_m"]
        assert lin["supervisor"]["slave"]["saturated_steps"] == 0
        assert "prediction_floor_predicted_rms_m" not in held
    step = replace(BASE, force=ForceProfile.named("step"), limits=dgpc.NO_LIMITS)
    _, held = _run(step)
    _, lin = _run(replace(step, force_predictor=LINEAR))
    assert lin["prediction_floor_predicted_rms_m"] > 1.3 * held["prediction_floor_rms_m"]
    assert lin["rms_error_m"] > 1.2 * held["rms_error_m"]


def test_toml_selects_and_checks_the_predictor(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[force_predictor]\nkind = "linear"\nforgetting = 0.6\n')
    s = from_toml(p)
    assert s.force_predictor == fp.ForcePredictorConfig("linear", 0.6, 0.5)
    for body, msg in (('kind = "quadratic"', "kind = 'quadratic'"), ("forgetting = 1.0", r"in \(0, 1\)"),
                      ("horizon_s = 0", "horizon_s = 0"), ('forgetting = "0.5"', "forgetting = '0.5'"),
                      ("lambda = 0.5", "unknown key")):
        p.write_text(f'[force_predictor]\nkind = "linear"\n{body}\n' if "kind" not in body else
                     f"[force_predictor]\n{body}\n")
        with pytest.raises(ValueError, match=msg):
            from_toml(p)


def test_distributed_slave_runs_the_predictor_exactly_as_teleop_sim(tmp_path):
    """`teleop run` on a TOML that selects the predictor: real processes over Zenoh, the slave process
    builds its controller with make_slave_side, so the run equals `teleop sim` of the same TOML, and
    not the held-F_h run. A run with late samples (a loaded machine: the slave then conceals or holds)
    is repeated once before the exactness is asserted."""
    import json
    import subprocess
    import sys

    toml = tmp_path / "fast-fpred.toml"
    toml.write_text('base = "fast"\nname = "fast-fpred"\n[force_predictor]\nkind = "linear"\n')
    for attempt in range(2):
        out = tmp_path / f"out{attempt}"
        r = subprocess.run([sys.executable, "-m", "teleop.shared.cli", "run", "--scenario", str(toml), "--out",
                            str(out), "--quiet", "--allow-hold"], capture_output=True, text=True, timeout=150,
                           check=False)
        assert r.returncode == 0, r.stdout + r.stderr
        s = json.loads((out / "summary.json").read_text())
        if all(s[d]["late"] == 0 and s[d]["lost"] == 0 for d in ("ms", "sm")):
            break
    assert all(s[d]["late"] == 0 and s[d]["lost"] == 0 for d in ("ms", "sm")), (s["ms"], s["sm"])
    assert s["max_abs_diff_vs_sim_m"] <= 1e-6
    fast = builtin()["fast"]
    held = sim.simulate(fast, poles=False).traces["x_s"]
    pred = sim.simulate(from_toml(toml), poles=False).traces["x_s"]
    assert np.max(np.abs(pred - held)) > 5e-3  # the slave's run is the predictor's, not the held one
    assert s["prediction_floor_predicted_rms_m"] < 0.5 * s["prediction_floor_rms_m"]
