import control
import numpy as np
import pytest
from scipy.signal import cont2discrete, ss2tf
from teleop.shared.core.models import DiscreteMech, MechParams, PlantParams, continuous_ss
from teleop.shared.core.poly import ss_to_poly

TS = 0.05


@pytest.mark.parametrize("which", ["master", "slave", "global"])
def test_zoh_equals_scipy_and_python_control(which):
    p = PlantParams()
    mech = {"master": p.master, "slave": p.slave, "global": p.global_slave}[which]
    d = DiscreteMech.from_params(mech, TS)
    A, B = continuous_ss(mech)
    Ad, Bd, *_ = cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), TS, method="zoh")
    np.testing.assert_allclose(d.Ad, Ad, rtol=0, atol=1e-14)
    np.testing.assert_allclose(d.Bd, Bd, rtol=0, atol=1e-14)
    sysd = control.c2d(control.ss(A, B, np.eye(2), np.zeros((2, 1))), TS, method="zoh")
    np.testing.assert_allclose(d.Ad, sysd.A, atol=1e-14)
    np.testing.assert_allclose(d.Bd, sysd.B, atol=1e-14)


def test_global_slave_is_slave_plus_environment():
    g = PlantParams().global_slave
    assert (g.M, g.B, g.K) == pytest.approx((2.5, 2.6, 0.6))


def test_step_response_matches_python_control():
    mech = PlantParams().master
    d = DiscreteMech.from_params(mech, TS)
    sysd = control.c2d(control.tf([1.0], [mech.M, mech.B, mech.K]), TS, method="zoh")
    _, y = control.step_response(sysd, T=np.arange(0, 41) * TS)
    np.testing.assert_allclose(d.step_response(40), y[1:41], atol=1e-12)
    # static gain 1/K after long enough
    assert d.step_response(4000)[-1] == pytest.approx(1.0 / mech.K, rel=1e-6)


def test_double_integrator_polynomials():
    Ad = np.array([[1.0, TS], [0.0, 1.0]])  # y'' = w (eq. (11)) sampled with a zero-order hold, exactly
    Bd = np.array([[TS**2 / 2], [TS]])
    A, B = ss_to_poly(Ad, Bd, np.array([1.0, 0.0]))
    np.testing.assert_allclose(A, [1.0, -2.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(B, [TS**2 / 2, TS**2 / 2], atol=1e-15)
    num, den = ss2tf(Ad, Bd, np.array([[1.0, 0.0]]), np.zeros((1, 1)))
    # scipy gives num/den in powers of z: num = [0, b0, b1], den = [1, a1, a2]
    np.testing.assert_allclose(den, A, atol=1e-12)
    np.testing.assert_allclose(num[0][1:], B, atol=1e-15)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="mass must be > 0"):
        PlantParams(slave=MechParams(0.0, 1.0, 1.0)).validate()
    with pytest.raises(ValueError, match="finite"):
        PlantParams(master=MechParams(1.0, float("nan"), 1.0)).validate()
