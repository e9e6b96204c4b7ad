"""The coupled horizon (Hp > d + 1): the future environment force predicted from the internal model,
eqs. (17)-(18), checked against a forward simulation of the same state-space model, and G_m / C_m
against the direct double loop they were first written as."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
from teleop.shared.core.dgpc import DGPCDesign
from teleop.shared.core.scenario import builtin


def _design(Hp: int, Hu: int, Ts: float, h: float, Hw: int = 5) -> DGPCDesign:
    p1 = builtin()["paper-1"]
    cfg = replace(p1.dgpc, Ts=Ts, h=h, Hp=Hp, Hu=Hu, Hw=Hw)
    return DGPCDesign(cfg, p1.model)


CASES = [(10, 6, 0.05, 0.25), (60, 30, 0.001, 0.02), (40, 40, 0.01, 0.1)]


@pytest.mark.parametrize(("Hp", "Hu", "Ts", "h"), CASES)
def test_coupled_force_prediction_equals_a_forward_simulation(Hp: int, Hu: int, Ts: float, h: float) -> None:
    des = _design(Hp, Hu, Ts, h)
    nc = des.nc
    assert nc == Hp - 1 - des.cfg.d > 0
    Ad, Bd = des.model.Ad, des.model.Bd[:, 0]
    Ke, Be = des.model_params.env.K, des.model_params.env.B
    rng = np.random.default_rng(3)
    for _ in range(5):
        z = rng.normal(size=2)
        w_prev = rng.normal()
        dw = rng.normal(size=Hu)
        w = w_prev + np.cumsum(np.concatenate([dw, np.zeros(max(0, nc - Hu))]))[:nc]  # w(n+q), q < nc
        x, fe = z.copy(), []
        for q in range(nc):
            x = Ad @ x + Bd * w[q]
            fe.append(Ke * x[0] + Be * x[1])
        pred = des.cp_z @ z + des.cp_w * w_prev + des.cp_dw @ dw
        np.testing.assert_allclose(pred, fe, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(fe).max()))


@pytest.mark.parametrize(("Hp", "Hu", "Ts", "h"), CASES)
def test_master_coupling_matches_the_direct_loop(Hp: int, Hu: int, Ts: float, h: float) -> None:
    des = _design(Hp, Hu, Ts, h)
    d, nc = des.cfg.d, des.nc
    hm = des.master.pulse_response(d + Hp)
    Cm = np.zeros((len(des.m_rows), nc))
    for r, ii in enumerate(des.m_rows):
        for i in range(1, nc + 1):
            lag = ii - 2 * d - i
            if lag >= 1:
                Cm[r, i - 1] = hm[lag - 1]
    np.testing.assert_array_equal(des.Cm, Cm)
    np.testing.assert_allclose(des.Gm, Cm[1:] @ des.cp_dw, rtol=0, atol=0)
    assert np.count_nonzero(Cm) > 0


def test_a_long_coupled_horizon_designs_quickly() -> None:
    """lan-1khz (d = 20, Hp = 500: 479 coupled steps) took 5-7 s in the O(nc^2) matrix-power loop."""
    scen = builtin()["lan-1khz"]
    t = time.perf_counter()
    des = DGPCDesign(scen.dgpc, scen.model)
    dt = time.perf_counter() - t
    assert des.nc == 479
    assert dt < 3.0, dt  # generous: ~0.1-0.3 s for the coupling here, the rest is the design's algebra
