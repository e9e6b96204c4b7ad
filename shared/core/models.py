"""Plant models of the paper, eqs. (1)-(4), and their exact zero-order-hold discretisation.

Master (1):        M_m x_m'' + B_m x_m' + K_m x_m = F_h(t) - F_e(t - h_sm)
Slave (2):         M_s x_s'' + B_s x_s' + K_s x_s = u_s(t - h_ms) - F_e(t)
Environment (3):   F_e = B_e x_s' + K_e x_s            (massless, M_e = 0 in the paper's table)
Global slave (4):  M_s x_s'' + B_se x_s' + K_se x_s = u_s,  B_se = B_s + B_e, K_se = K_s + K_e

Because (3) is algebraic in the slave state, (2) with (3) substituted *is* (4): the simulator
integrates (4) and evaluates F_e from the state with (3).
Inputs are held constant over each sampling period (ZOH); the discretisation is exact
(matrix exponential of the augmented matrix), checked against scipy in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class MechParams:
    """Mass (kg), damping (N s/m) and stiffness (N/m) of a 1-DOF mechanical impedance."""

    M: float
    B: float
    K: float

    def validate(self, name: str, allow_massless: bool = False) -> None:
        for attr in ("M", "B", "K"):
            v = getattr(self, attr)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name}.{attr} = {v!r}: must be a finite number >= 0")
        if not allow_massless and self.M <= 0:
            raise ValueError(f"{name}.M = {self.M!r}: a mass must be > 0")


@dataclass(frozen=True)
class PlantParams:
    """The paper's table (section 5) by default."""

    master: MechParams = field(default_factory=lambda: MechParams(1.5, 1.5, 1.0))
    slave: MechParams = field(default_factory=lambda: MechParams(2.5, 2.5, 0.5))
    env: MechParams = field(default_factory=lambda: MechParams(0.0, 0.1, 0.1))

    def validate(self) -> None:
        self.master.validate("master")
        self.slave.validate("slave")
        self.env.validate("env", allow_massless=True)
        if self.env.M != 0.0:
            raise ValueError("env.M must be 0: the environment model (3) is massless")

    @property
    def global_slave(self) -> MechParams:
        """Eq. (4): slave and environment in contact."""
        return MechParams(self.slave.M + self.env.M, self.slave.B + self.env.B, self.slave.K + self.env.K)

    def scaled_slave(self, mass_factor: float, damping_factor: float) -> PlantParams:
        s = self.slave
        return replace(self, slave=MechParams(s.M * mass_factor, s.B * damping_factor, s.K))


def continuous_ss(p: MechParams) -> tuple[np.ndarray, np.ndarray]:
    """State x = [position, velocity], input = force."""
    A = np.array([[0.0, 1.0], [-p.K / p.M, -p.B / p.M]])
    B = np.array([[0.0], [1.0 / p.M]])
    return A, B


def zoh(A: np.ndarray, B: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH: expm([[A, B], [0, 0]] Ts) = [[Ad, Bd], [0, I]]."""
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A
    aug[:n, n:] = B
    e = expm(aug * Ts)
    return e[:n, :n], e[:n, n:]


@dataclass(frozen=True)
class DiscreteMech:
    """x(k+1) = Ad x(k) + Bd f(k) for a mass-spring-damper with ZOH force."""

    Ad: np.ndarray
    Bd: np.ndarray

    @classmethod
    def from_params(cls, p: MechParams, Ts: float) -> DiscreteMech:
        return cls(*zoh(*continuous_ss(p), Ts))

    def step(self, x: np.ndarray, f: float) -> np.ndarray:
        return self.Ad @ x + self.Bd[:, 0] * f

    def step_response(self, n: int) -> np.ndarray:
        """Position after 1..n samples of a unit force step from rest."""
        x = np.zeros(2)
        out = np.empty(n)
        for i in range(n):
            x = self.step(x, 1.0)
            out[i] = x[0]
        return out

    def pulse_response(self, n: int) -> np.ndarray:
        """Position at 1..n samples after a one-sample unit force pulse (Markov parameters)."""
        out = np.empty(n)
        x = self.Bd[:, 0].copy()
        for i in range(n):
            out[i] = x[0]
            x = self.Ad @ x
        return out


def environment_force(env: MechParams, x: float, v: float) -> float:
    """Eq. (3)."""
    return env.B * v + env.K * x
