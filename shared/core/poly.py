"""Polynomials in the backward shift z^-1, CARIMA models (12)-(13) and the Diophantine
equations (21)-(24), solved for every horizon j at once.

A polynomial is a 1-D float array of coefficients in ascending powers of z^-1:
p = [p0, p1, p2] means p0 + p1 z^-1 + p2 z^-2.

CARIMA (13) with C = 1 (the paper's choice, section 4):  A Delta y(k) = B Delta u(k-1) + xi(k),
so the j-step predictor is (eqs. 23-25 with h = 0):
    y_hat(k+j) = G_j Delta u(k+j-1) + H_j Delta u(k-1) + F_j y(k)
with 1 = E_j A Delta + z^-j F_j              (23)   [C = E_j A Delta + z^-j F_j for a general C (21)]
     E_j B = G_j + z^-j H_j                   (24)   [E_j B = C G_j + z^-j H_j for a general C (22)]
((21)-(22) are written in the paper for the master through the slave, A_sem and C_sem = A_se2 C_m;
we keep the master input explicit and solve them with A_m and C = 1: docs/paper-choices.md, section 4.)
deg E_j = deg G_j = j - 1.  G_j's coefficients are the model's step-response samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DELTA = np.array([1.0, -1.0])  # Delta(z^-1) = 1 - z^-1


def trim(p: np.ndarray, tol: float = 0.0) -> np.ndarray:
    p = np.atleast_1d(np.asarray(p, dtype=float))
    nz = np.nonzero(np.abs(p) > tol)[0]
    return p[: nz[-1] + 1] if nz.size else np.zeros(1)


def pmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.convolve(np.asarray(a, float), np.asarray(b, float))


def padd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(len(a), len(b))
    out = np.zeros(n)
    out[: len(a)] += a
    out[: len(b)] += b
    return out


def shift(p: np.ndarray, n: int) -> np.ndarray:
    """z^-n p."""
    return np.concatenate([np.zeros(n), np.asarray(p, float)])


def series_div(num: np.ndarray, den: np.ndarray, n: int) -> np.ndarray:
    """First n coefficients of num/den as a power series in z^-1 (den[0] != 0)."""
    num = np.asarray(num, float)
    den = np.asarray(den, float)
    if den[0] == 0.0:
        raise ValueError("series_div: den[0] must be non-zero")
    q = np.zeros(n)
    if len(den) == 1 and den[0] == 1.0:
        # C = 1 (the paper's choice): the long division below would return num itself, term by term
        # (x / 1.0 and x - q * 1.0 are exact), in O(n) Python steps per call, O(J^2) per design
        k = min(len(num), n)
        q[:k] = num[:k]
        return q
    r = np.zeros(n + len(den))
    r[: min(len(num), len(r))] = num[: len(r)]
    for i in range(n):
        q[i] = r[i] / den[0]
        r[i : i + len(den)] -= q[i] * den
    return q


@dataclass(frozen=True)
class Diophantine:
    """E_j, F_j, G_j, H_j for j = 1..J (lists indexed j-1)."""

    E: list[np.ndarray]
    F: list[np.ndarray]
    G: list[np.ndarray]
    H: list[np.ndarray]


def solve_diophantine(A: np.ndarray, B: np.ndarray, J: int, C: np.ndarray | None = None) -> Diophantine:
    """Solve (21)/(23) and (22)/(24) for j = 1..J with A_tilde = A Delta.

    (21): C = E_j A Delta + z^-j F_j  ;  (22): E_j B = C G_j + z^-j H_j  ((23)-(24) with C = 1).
    All E_j are truncations of one series C / (A Delta), so one long division serves every j.
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    C = np.ones(1) if C is None else np.asarray(C, float)
    if A[0] != 1.0 or C[0] != 1.0:
        raise ValueError("A and C must be monic (leading coefficient 1)")
    At = pmul(A, DELTA)
    e_series = series_div(C, At, J)
    Es, Fs, Gs, Hs = [], [], [], []
    for j in range(1, J + 1):
        E = e_series[:j].copy()
        rem = padd(C, -pmul(E, At))  # = z^-j F_j
        if np.any(np.abs(rem[:j]) > 1e-9 * max(1.0, np.abs(rem).max())):
            raise ArithmeticError("Diophantine remainder has low-order terms: inconsistent division")
        F = rem[j:] if len(rem) > j else np.zeros(1)
        EB = pmul(E, B)
        G = series_div(EB, C, j)
        rem2 = padd(EB, -pmul(C, G))  # = z^-j H_j
        H = rem2[j:] if len(rem2) > j else np.zeros(1)
        Es.append(E)
        Fs.append(trim(F) if len(F) else np.zeros(1))
        Gs.append(G)
        Hs.append(H if len(H) else np.zeros(1))
    return Diophantine(Es, Fs, Gs, Hs)


def ss_to_poly(Ad: np.ndarray, Bd: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Discrete state space (single input, output c x) to A(z^-1) y(k) = B(z^-1) u(k-1).

    A = det(I - z^-1 Ad) (monic), B from the Markov parameters: B = A * (c Bd + c Ad Bd z^-1 + ...)
    truncated to degree n-1 (exact for an n-th order system).
    """
    n = Ad.shape[0]
    A = np.poly(Ad)  # coefficients of det(zI - Ad) in descending z = ascending z^-1 after z^-n
    markov = np.empty(n)
    x = Bd[:, 0].copy()
    for i in range(n):
        markov[i] = c @ x
        x = Ad @ x
    B = pmul(A, markov)[:n]
    return np.asarray(A, float), B
