"""Concealment of samples that the playout buffer could not deliver in time (pure).

A missing master sample is predicted with the master model (1) from the last sample used and the
known force history (F_h held, the felt force from the slave's own F_e history), never held stale.
A missing slave sample is predicted with the nominal global-slave model (4), u_s held."""

from __future__ import annotations

import numpy as np

from .models import DiscreteMech, PlantParams, environment_force
from .samples import MasterState, SlaveState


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
        self.last = MasterState(0.0, 0.0, 0.0, 0.0)  # the last sample used
        self.trend = 0.0  # F_h(prev) - F_h(prev-1) of the last two samples used
        self.concealed = 0

    def use(self, sample: MasterState | np.ndarray) -> MasterState:
        s = MasterState.of(sample)
        self.trend = s.F_h - self.last.F_h
        self.last = s
        return s

    def conceal(self, felt_assumed: float) -> MasterState:
        """Sample of the next state from the last one: the master moved under u_m = F_h - F_e,felt
        with F_h continuing its trend and the felt force the slave knows it sent."""
        F_h = self.last.F_h + self.trend
        x = self.model.step(self.last.X, F_h - felt_assumed)
        self.concealed += 1
        trend = self.trend
        out = self.use(MasterState(float(x[0]), float(x[1]), F_h, float(felt_assumed)))
        self.trend = trend
        return out


class SlaveConcealer:
    def __init__(self, params: PlantParams, Ts: float):
        self.params = params
        self.model = DiscreteMech.from_params(params.global_slave, Ts)
        self.last = SlaveState(0.0, 0.0, 0.0, 0.0)  # the last sample used
        self.concealed = 0

    def use(self, sample: SlaveState | np.ndarray) -> SlaveState:
        self.last = SlaveState.of(sample)
        return self.last

    def conceal(self) -> SlaveState:
        """The next state under the held command u_s, and its F_e by (3)."""
        last = self.last
        x = self.model.step(last.X, last.u_s)
        self.concealed += 1
        return self.use(SlaveState(float(x[0]), float(x[1]), float(environment_force(self.params.env, x[0], x[1])),
                                   last.u_s))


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
