"""Concealment of samples that the playout buffer could not deliver in time (pure).

A missing master sample is predicted with the master model (1) from the last sample used and the
known force history (F_h held, the felt force from the slave's own F_e history), never held stale.
A missing slave sample is predicted with the nominal global-slave model (4), u_s held."""

from __future__ import annotations

import numpy as np

from .models import DiscreteMech, PlantParams, environment_force


class MasterConcealer:
    def __init__(self, params: PlantParams, Ts: float):
        self.model = DiscreteMech.from_params(params.master, Ts)
        self.last = np.zeros(4)  # x_m, v_m, F_h(prev), F_e felt(prev) of the last sample used
        self.concealed = 0

    def use(self, sample_vec: np.ndarray) -> np.ndarray:
        self.last = np.asarray(sample_vec, float).copy()
        return self.last

    def conceal(self, felt_assumed: float) -> np.ndarray:
        """Sample of the next state from the last one: the master moved under u_m = F_h - F_e,felt
        with F_h held at its last known value and the felt force the slave knows it sent."""
        x = self.model.step(self.last[:2], self.last[2] - felt_assumed)
        self.concealed += 1
        return self.use(np.array([x[0], x[1], self.last[2], felt_assumed]))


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
