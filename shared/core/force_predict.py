"""Beyond the held F_h (issue 11, item 4): an optional operator-force predictor for the DGPC's master
prediction. The paper's assumption, and the default, is F_h held at its latest known value over the
whole prediction (eq. 26 with u_m = F_h(m0-1) - F_e(.-h)).

kind = "linear": the trend of the received F_h samples, estimated by exponentially weighted least
squares (recursive least squares with forgetting factor lambda) of a line through the samples
F_h(k), k <= m0-1, and extrapolated from the latest sample:

    F_hat(m0 - 1 + j) = F_h(m0 - 1) + theta_1 * min(j, H),   j = 1 .. d + H_p

theta_1 the fitted slope per sample, H = horizon_s / Ts (None: the whole prediction). Choices
(docs/tuning.md, "Beyond the held F_h"): the line is anchored at the latest sample, not at the fitted
value there (no bias on a held force, and the held-F_h DGPC is the theta_1 = 0 case); until two
samples have weight the slope is 0 (held).

Effect on the DGPC: F_h enters (26) only through the master input, so the predicted force moves the
master prediction at row i = d + j by theta_1 * sum_c h_m(i-1-c) min(c+1, H) (h_m the master's pulse
response): a fixed vector per design times one scalar per step. The DGPC adds it to its reference
as the supervisor's targets are added (dgpc.DGPC, `target`), so it runs in `teleop sim` and in the
slave process alike. `predicted_floor` recomputes the predictor's floor independently by state-space
propagation of the master (as metrics.prediction_floor does for the held force).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from .conceal import MasterPredictor
from .models import DiscreteMech, PlantParams

Kind = Literal["held", "linear"]


@dataclass(frozen=True)
class ForcePredictorConfig:
    """[force_predictor] of a scenario TOML. kind = "held" is the paper's (and the default)."""

    kind: Kind = "held"
    forgetting: float = 0.5          # lambda: weight of a sample one period older (0 < lambda < 1)
    horizon_s: float | None = 0.5    # extrapolate the trend this far ahead at most, then hold it (None: all)

    def validate(self) -> None:
        problems = []
        if self.kind not in ("held", "linear"):
            problems.append(f"kind = {self.kind!r}: use 'held' (the paper's) or 'linear'")
        f = self.forgetting
        if isinstance(f, bool) or not isinstance(f, int | float) or not 0.0 < f < 1.0:
            problems.append(f"forgetting = {f!r} must be a number in (0, 1)")
        h = self.horizon_s
        if h is not None and (isinstance(h, bool) or not isinstance(h, int | float) or not h > 0):
            problems.append(f"horizon_s = {h!r} must be a number > 0 (leave it out for the whole prediction)")
        if problems:
            raise ValueError("invalid [force_predictor]: " + "; ".join(problems))

    @property
    def enabled(self) -> bool:
        return self.kind != "held"


class TrendRLS:
    """Exponentially weighted least-squares line through a stream of samples (pure; one update per
    sample). Coordinates relative to the newest sample (x = 0 newest, -1 the one before, ...), so the
    discounted sums stay O(1/(1-lambda)) however long the run."""

    __slots__ = ("lam", "last", "s0", "s1", "s2", "sxy", "sy")

    def __init__(self, forgetting: float):
        self.lam = forgetting
        self.s0 = self.s1 = self.s2 = self.sy = self.sxy = 0.0
        self.last = 0.0

    def update(self, y: float) -> None:
        lam, s0, s1 = self.lam, self.s0, self.s1
        # every older sample moves one step back (x -> x - 1), then the new one enters at x = 0
        self.s2 = lam * (self.s2 - 2.0 * s1 + s0)
        self.sxy = lam * (self.sxy - self.sy)
        self.s1 = lam * (s1 - s0)
        self.s0 = lam * s0 + 1.0
        self.sy = lam * self.sy + y
        self.last = y

    @property
    def slope(self) -> float:
        """theta_1 of the weighted fit y ~ theta_0 + theta_1 x (0 while the fit is degenerate)."""
        det = self.s0 * self.s2 - self.s1 * self.s1
        if det <= 1e-12 * max(1.0, self.s0 * self.s2):
            return 0.0
        return (self.s0 * self.sxy - self.s1 * self.sy) / det


def future_deltas(cfg: ForcePredictorConfig, slope: float, n: int, Ts: float) -> np.ndarray:
    """F_hat(m0 - 1 + j) - F_h(m0 - 1) for j = 1 .. n."""
    j = np.arange(1, n + 1, dtype=float)
    if cfg.horizon_s is not None:
        j = np.minimum(j, cfg.horizon_s / Ts)
    return slope * j


class ForcePrediction:
    """The predictor as the DGPC uses it: per master sample, the offset of the master prediction over
    the DGPC's rows (i = d, then d + Hw .. d + Hp) caused by the predicted instead of the held F_h."""

    def __init__(self, cfg: ForcePredictorConfig, design) -> None:
        cfg.validate()
        self.cfg = cfg
        self.rls = TrendRLS(cfg.forgetting)
        d, Hp, Ts = design.cfg.d, design.cfg.Hp, design.cfg.Ts
        hm = design.master.pulse_response(d + Hp)
        ramp = future_deltas(cfg, 1.0, d + Hp, Ts)  # per unit slope: F_hat(m0 + c) - held, c = 0 ..
        self.ramp = np.array([hm[i - 1 - np.arange(i)] @ ramp[:i] for i in design.m_rows])
        self.slope = 0.0

    def step(self, F_h_prev: float) -> tuple[np.ndarray, float]:
        """Take the sample's F_h(m0-1); return (offset over j = Hw..Hp, offset of the logged x_m_pred)."""
        self.rls.update(float(F_h_prev))
        s = self.slope = self.rls.slope
        return s * self.ramp[1:], s * float(self.ramp[0])


def make(cfg: ForcePredictorConfig, design) -> ForcePrediction | None:
    return ForcePrediction(cfg, design) if cfg.enabled else None


def predicted_floor(x_m: np.ndarray, v_m: np.ndarray, F_h: np.ndarray, F_e_felt: np.ndarray, params: PlantParams,
                    Ts: float, d: int, cfg: ForcePredictorConfig) -> np.ndarray:
    """x_hat_m(n | data up to n - d, F_h by the predictor): the floor of metrics.prediction_floor with
    the held force replaced by the predicted one. Its own predictor fed with F_h(0 .. m0-1) in order and
    a state-space propagation of the true master: independent of the DGPC's ramp vector."""
    N = len(x_m)
    out = np.zeros(N)
    rls = TrendRLS(cfg.forgetting)
    model = DiscreteMech.from_params(params.master, Ts)
    held = MasterPredictor(params, Ts, d)
    for n in range(N):
        m0 = n - d
        F_held = F_h[m0 - 1] if m0 >= 1 else 0.0  # the sample of state m0 carries F_h(m0 - 1)
        rls.update(F_held)  # as the DGPC's: one sample per step, the zero ones before the start too
        if m0 < 0:
            continue
        if not cfg.enabled:
            out[n] = held.predict(np.array([x_m[m0], v_m[m0]]), F_held, F_e_felt[m0:n])[0]
            continue
        F_hat = F_held + future_deltas(cfg, rls.slope, d, Ts)
        X = np.array([x_m[m0], v_m[m0]])
        for c in range(d):
            X = model.step(X, F_hat[c] - F_e_felt[m0 + c])
        out[n] = X[0]
    return out


def floor_metrics(traces: dict, params: PlantParams, Ts: float, d: int, cfg: ForcePredictorConfig) -> dict:
    """With a predictor: its own floor and the run's RMS error over it (the held-F_h floor of
    metrics.tracking_metrics stays what it is). Nothing for the paper's held F_h."""
    if not cfg.enabled:
        return {}
    x_m = np.asarray(traces["x_m"], float)
    pred = predicted_floor(x_m, traces["v_m"], traces["F_h"], traces["F_e_felt"], params, Ts, d, cfg)
    floor = float(np.sqrt(np.mean(np.square(x_m - pred)))) if x_m.size else float("nan")
    err = float(np.sqrt(np.mean(np.square(np.asarray(traces["x_s"], float) - x_m)))) if x_m.size else float("nan")
    return {"prediction_floor_predicted_rms_m": floor, "floor_ratio_predicted": err / floor if floor > 0 else None}


__all__ = ["ForcePrediction", "ForcePredictorConfig", "TrendRLS", "floor_metrics", "future_deltas", "make",
           "predicted_floor"]
