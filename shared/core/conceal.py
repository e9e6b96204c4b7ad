"""Concealment of samples that the playout buffer could not deliver in time (pure).

A missing master sample is predicted with the master model (1) from the last sample used and the
known force history (F_h held, the felt force from the slave's own F_e history), never held stale.
A missing slave sample is predicted with the nominal global-slave model (4), u_s held."""

from __future__ import annotations

import numpy as np

from .models import DiscreteMech, PlantParams, environment_force


class MasterConcealer:
    """Missing master samples, predicted from the last one used.

    The DGPC predicts the master d + Hp steps ahead with F_h held, so its reference is very
    sensitive to F_h: holding F_h over a concealed sample freezes the trend that every real sample
    advances, and the first real sample after the gap then moves the reference by the whole missed
    trend at once. The concealed operator force therefore continues the last known trend
    (F_h(j) = F_h(j-1) + (F_h(j-1) - F_h(j-2))), which for a smooth human force keeps the
    reference on the path the real samples would have taken. The felt force is the one the slave
    knows it sent."""

    def __init__(self, params: PlantParams, Ts: float):
        self.model = DiscreteMech.from_params(params.master, Ts)
        self.last = np.zeros(4)  # x_m, v_m, F_h(prev), F_e felt(prev) of the last sample used
        self.trend = 0.0  # F_h(prev) - F_h(prev-1) of the last two samples used
        self.concealed = 0

    def use(self, sample_vec: np.ndarray) -> np.ndarray:
        v = np.asarray(sample_vec, float).copy()
        self.trend = v[2] - self.last[2]
        self.last = v
        return self.last

    def conceal(self, felt_assumed: float) -> np.ndarray:
        """Sample of the next state from the last one: the master moved under u_m = F_h - F_e,felt
        with F_h continuing its trend and the felt force the slave knows it sent."""
        F_h = self.last[2] + self.trend
        x = self.model.step(self.last[:2], F_h - felt_assumed)
        self.concealed += 1
        trend = self.trend
        out = self.use(np.array([x[0], x[1], F_h, felt_assumed]))
        self.trend = trend
        return out


class SlaveConcealer:
    def __init__(self, params: PlantParams, Ts: float):
        self.params = params
        self.model = DiscreteMech.from_params(params.global_slave, Ts)
        self.last = np.zeros(4)  # x_s, v_s, F_e, u_s(prev)
        self.concealed = 0

    def use(self, sample_vec: np.ndarray) -> np.ndarray:
        self.last = np.asarray(sample_vec, float).copy()
        return self.last

    def conceal(self) -> np.ndarray:
        x = self.model.step(self.last[:2], self.last[3])
        self.concealed += 1
        return self.use(np.array([x[0], x[1], environment_force(self.params.env, x[0], x[1]), self.last[3]]))


class MasterPredictor:
    """State-space prediction of the master d steps ahead with F_h held (the notes' prediction floor,
    the open-loop baseline and the concealment of missing master samples all use it)."""

    def __init__(self, params: PlantParams, Ts: float, d: int):
        m = DiscreteMech.from_params(params.master, Ts)
        self.M = params.master
        self.d = d
        self.phi = np.linalg.matrix_power(m.Ad, d)
        self.psi = np.zeros((2, d))  # column c multiplies u_m(m0 + c)
        for c in range(d):
            self.psi[:, c] = np.linalg.matrix_power(m.Ad, d - 1 - c) @ m.Bd[:, 0]

    def predict(self, X0: np.ndarray, F_h_held: float, F_e_felt: np.ndarray) -> np.ndarray:
        """X_m(m0 + d) from X_m(m0), with u_m(m0 + c) = F_h_held - F_e_felt[c], c = 0..d-1."""
        return self.phi @ X0 + self.psi @ (F_h_held - F_e_felt)
