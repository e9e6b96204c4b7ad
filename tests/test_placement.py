"""The two placements against each other and against independent computations (docs/placement.md):
identical traces where the maths says they must be, eqs. (9)-(10) against a scipy discretisation,
the spectral radius against a long run's growth rate, and what the stability map claims."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import cont2discrete
from teleop.shared.core.dgpc import DGPCDesign
from teleop.shared.core.placement import growth_rate, scenario_at, spectral_radius, variant_radius
from teleop.shared.core.scenario import builtin
from teleop.shared.core.sim import Loop, simulate


def _as_operator(scen):
    return replace(scen, name=scen.name + "-operator", dgpc=replace(scen.dgpc, placement="operator"))


@pytest.mark.parametrize("fast", [True, False])
def test_placements_give_the_same_traces_on_the_nominal_loop(fast, monkeypatch):
    """Plant = model and delays = h: (9)-(10) reconstruct F_e exactly and e = 0 at every index, so
    the paper's placement must command exactly what the slave placement commands."""
    import teleop.shared.core.dgpc as dg

    monkeypatch.setattr(dg, "FAST", fast)
    a = simulate(builtin()["paper-1"], poles=False).traces
    b = simulate(builtin()["paper-1-operator"], poles=False).traces
    assert np.abs(a["u_s"]).max() > 1.0
    scale = np.abs(a["u_s"]).max()
    np.testing.assert_allclose(b["u_s"], a["u_s"], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(b["x_s"], a["x_s"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(b["x_m_pred"], a["x_m_pred"], rtol=0, atol=1e-10)
    assert np.abs(b["e"]).max() < 1e-12


def _nominal_slave_zoh(params, Ts):
    """The global slave (4) discretised by scipy (not by models.zoh)."""
    gs = params.global_slave
    A = np.array([[0.0, 1.0], [-gs.K / gs.M, -gs.B / gs.M]])
    B = np.array([[0.0], [1.0 / gs.M]])
    Ad, Bd, *_ = cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), Ts, method="zoh")
    return Ad, Bd[:, 0]


@pytest.mark.parametrize("name", ["paper-1", "model-error-plus", "model-error-minus"])
@pytest.mark.parametrize("fast", [True, False])
def test_fe_reconstruction_9_10_against_state_space(name, fast):
    """After DGPC.step_operator the F_e register holds F_e(n-2d+1 .. n) of (9)-(10): the nominal
    slave propagated from the 2d-old sample with the commands the controller sent. Checked against
    the same propagation with scipy's discretisation, off-nominal too (where it differs from the
    true F_e), and against the true F_e on the nominal loop."""
    scen = _as_operator(builtin()[name])
    loop = Loop(scen)
    loop.ctrl.c.fast = fast
    d = scen.dgpc.d
    Ad, Bd = _nominal_slave_zoh(scen.model, scen.Ts)
    env = scen.model.env
    F = scen.force(np.arange(400) * scen.Ts)
    X_hist, u_hist, Fe_true = [], [], []
    checked = 0
    for n in range(400):
        X_hist.append(loop.slave.X.copy())
        Fe_true.append(loop.slave.F_e)
        out, _, _ = loop.step(F[n])
        u_hist.append(out.u_s)
        if n >= 2 * d + 5 and n % 37 == 0:
            X = X_hist[n - 2 * d].copy()
            est = []
            for i in range(2 * d):
                X = Ad @ X + Bd * u_hist[n - 2 * d + i]
                est.append(env.K * X[0] + env.B * X[1])  # F_e(n-2d+1+i), eq. (10)
            # the register newest first: F_e(n) .. F_e(n-2d+1), F_e(n-2d)
            fe = loop.ctrl.c.fe
            np.testing.assert_allclose(fe[: 2 * d], est[::-1], rtol=0, atol=1e-12)
            assert fe[2 * d] == pytest.approx(Fe_true[n - 2 * d], abs=1e-15)
            if name == "paper-1":
                np.testing.assert_allclose(fe[1 : 2 * d], Fe_true[n - 1 : n - 2 * d : -1], rtol=0, atol=1e-12)
            checked += 1
            off_truth = abs(fe[1] - Fe_true[n - 1])
    assert checked >= 5
    if name != "paper-1":  # off-nominal the reconstruction is not the truth: the test above had work to do
        assert off_truth > 1e-4


def test_operator_error_is_the_2d_old_model_error():
    """e of the operator placement is x_s(n-2d) - y_hat(n-2d): the paper's e(k-h) of (29), i.e. the
    slave placement's e of 2d steps earlier, when both see the same plant and commands. Checked on
    model-error-plus against the error recomputed from the traces."""
    scen = _as_operator(builtin()["model-error-plus"])
    res = simulate(scen, poles=False)
    d = scen.dgpc.d
    tr = res.traces
    # the controller's internal model, rerun from its own w (independent of its registers)
    D = DGPCDesign(scen.dgpc, scen.model)
    X = np.zeros(2)
    yhat = []
    for w in tr["w"]:
        yhat.append(X[0])
        X = D.model.step(X, w)
    yhat = np.array(yhat)
    n = np.arange(2 * d, len(yhat))
    np.testing.assert_allclose(tr["e"][n], tr["x_s"][n - 2 * d] - yhat[n - 2 * d], rtol=0, atol=1e-12)
    assert np.abs(tr["e"]).max() > 1e-2


@pytest.mark.parametrize("name,placement", [("paper-2", "operator"), ("model-error-minus", "operator"),
                                            ("model-error-minus", "slave")])
def test_spectral_radius_agrees_with_the_growth_rate_of_a_long_run(name, placement):
    """The eigenvalues of the probed one-step map against a 3000-step free run (no eigenvalues)."""
    scen = replace(builtin()[name], dgpc=replace(builtin()[name].dgpc, placement=placement))
    rho = spectral_radius(scen)
    g = growth_rate(scen, steps=3000, window=1000)
    assert g == pytest.approx(rho, abs=1e-3)


def test_what_the_stability_map_says():
    """docs/placement.md's claims, each from its own closed loop:
    * the slave placement is stable at paper-2 and at +-50 % mass;
    * the operator placement is unstable at paper-2 and at -50 % mass;
    * its fragility is the 2d-old e, not the (9)-(10) reconstruction: with the true F_e instead the
      radius barely moves, with a fresh e it is the slave placement's;
    * at paper-2, e aligned on the true round trip restores stability."""
    b = builtin()
    p2, minus = b["paper-2"], b["model-error-minus"]
    assert spectral_radius(scenario_at(p2, "slave", 2.0, 1.0)) < 0.99
    assert spectral_radius(scenario_at(b["paper-1"], "slave", 1.0, 0.5)) < 0.99
    assert spectral_radius(scenario_at(b["paper-1"], "slave", 1.0, 1.5)) < 0.99
    built = spectral_radius(_as_operator(p2))
    assert built > 1.003
    assert variant_radius(p2, "delayed", "est") == pytest.approx(built, abs=1e-9)
    assert variant_radius(p2, "delayed", "true") == pytest.approx(built, abs=2e-3)
    assert variant_radius(p2, "fresh", "est") < 0.99
    assert variant_radius(p2, "aligned", "est") < 0.99
    rm = spectral_radius(_as_operator(minus))
    assert rm > 1.003
    assert variant_radius(minus, "delayed", "true") > 1.0
    assert variant_radius(minus, "fresh", "est") < 0.99
