import numpy as np
import pytest
from teleop.shared.core.dgpc import DGPCConfig, DGPCDesign
from teleop.shared.core.models import PlantParams
from teleop.shared.core.poly import DELTA, padd, pmul, series_div, shift, solve_diophantine


def test_gpc_textbook_vector():
    dio = solve_diophantine(np.array([1.0, -0.8]), np.array([0.4]), 4)
    np.testing.assert_allclose(dio.G[3], [0.4, 0.72, 0.976, 1.1808], atol=1e-12)
    # every G_j is a prefix of the same step response
    for j in range(1, 5):
        np.testing.assert_allclose(dio.G[j - 1], dio.G[3][:j])


def _check_identities(A, B, C, J):
    dio = solve_diophantine(A, B, J, C)
    At = pmul(A, DELTA)
    for j in range(1, J + 1):
        E, F, G, H = dio.E[j - 1], dio.F[j - 1], dio.G[j - 1], dio.H[j - 1]
        assert len(E) == j and len(G) == j
        lhs = padd(pmul(E, At), shift(F, j))          # (21)/(23): C = E A Delta + z^-j F
        np.testing.assert_allclose(padd(lhs, -np.asarray(C)), 0.0, atol=1e-10)
        lhs2 = padd(pmul(C, G), shift(H, j))          # (22)/(24): E B = C G + z^-j H
        np.testing.assert_allclose(padd(lhs2, -pmul(E, B)), 0.0, atol=1e-10)


def test_diophantine_identities_for_the_paper_models_every_j():
    design = DGPCDesign(DGPCConfig(), PlantParams())
    _check_identities(design.A_s, design.B_s, np.ones(1), 10)
    _check_identities(design.A_m, design.B_m, np.ones(1), 30)


def test_diophantine_identities_with_a_general_c():
    rng = np.random.default_rng(3)
    A = np.array([1.0, -1.2, 0.35])
    B = rng.normal(size=3)
    C = np.array([1.0, -0.5, 0.06])
    _check_identities(A, B, C, 15)


def test_series_div():
    q = series_div(np.array([1.0]), np.array([1.0, -0.5]), 6)
    np.testing.assert_allclose(q, 0.5 ** np.arange(6))
    with pytest.raises(ValueError):
        series_div(np.ones(1), np.array([0.0, 1.0]), 3)
