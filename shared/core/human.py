"""The operator: a force profile, or a human arm that follows an intended hand trajectory (pure).

With a fixed force profile a scheme that feeds a strong force back keeps the master still and then
"tracks" trivially (issue 19, item 8). The arm model compares every scheme on the same intended
motion instead: the hand is coupled to the handle through the arm's own stiffness and damping,

    F_h(n) = K_h (x_int(t_n) - x_m(n)) + B_h (v_int(t_n) - v_m(n)),   |F_h| <= F_max,

held over the period (the operator station samples it as it samples a force profile). This is the
standard mass-spring-damper arm of the teleoperation literature (Hogan 1989; Hashtrudi-Zaad &
Salcudean 2001 model Z_h = M_h s + B_h + K_h / s; the hand mass is lumped into the handle here).
Measured endpoint stiffness of a relaxed to moderately tense human arm is 100-700 N/m with damping
5-30 N s/m (Mussa-Ivaldi, Hogan & Bizzi 1985; Dolan, Friedman & Mussa-Ivaldi 1993). Defaults: K_h =
100 N/m, B_h = 10 N s/m (a relaxed grasp, the soft end, which the 20 Hz sampling of the paper's loop
can couple stably: the sampled coupling on the paper's 1.5 kg master has its poles at |z| = 0.84,
checked in tests/test_human.py), F_max = 50 N. The same block is the console's virtual coupling
(issue 21) with the person's cursor as x_int.

Intended motions: "paper" is the motion the paper force profile gives the paper's master in free space
(nothing felt): the same moves as the force runs, now as a target the arm holds whatever the scheme
feeds back; "sine" a 0.1 Hz sway of 0.5 m; "reach" 0 -> 0.8 m and back with pauses (raised-cosine
moves, analytic velocities)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .forces import ForceProfile
from .models import DiscreteMech, MechParams, PlantParams

MOTIONS = ("paper", "sine", "reach")


def _raised(t: np.ndarray, t0: float, rise: float) -> tuple[np.ndarray, np.ndarray]:
    """Raised-cosine step 0 -> 1 over [t0, t0 + rise] and its time derivative."""
    x = np.clip((t - t0) / rise, 0.0, 1.0)
    inside = (t > t0) & (t < t0 + rise)
    return 0.5 - 0.5 * np.cos(np.pi * x), np.where(inside, 0.5 * np.pi / rise * np.sin(np.pi * x), 0.0)


def _moves(t: np.ndarray, events: list[tuple[float, float]], rise: float) -> tuple[np.ndarray, np.ndarray]:
    x, v, level = np.zeros_like(t), np.zeros_like(t), 0.0
    for t0, new in events:
        s, ds = _raised(t, t0, rise)
        x, v, level = x + (new - level) * s, v + (new - level) * ds, new
    return x, v


def free_response(t: np.ndarray, params: MechParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The paper master's motion under the paper force profile with nothing felt (F_e,felt = 0), on the
    grid t (uniform, from 0): the motion that profile asks for in free space, as an intended motion."""
    p = params if params is not None else PlantParams().master
    Ts = float(t[1] - t[0]) if len(t) > 1 else 0.05
    m = DiscreteMech.from_params(p, Ts)
    F = ForceProfile.named("paper")(t)
    X, out = np.zeros(2), np.zeros((len(t), 2))
    for n, f in enumerate(F):
        out[n] = X
        X = m.step(X, float(f))
    return out[:, 0], out[:, 1]


def intended(name: str, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x_int, v_int) of a named intended motion at times t."""
    t = np.asarray(t, float)
    if name == "paper":
        return free_response(t)
    if name == "sine":
        w = 2 * math.pi * 0.1
        return 0.5 * np.sin(w * t), 0.5 * w * np.cos(w * t)
    if name == "reach":
        return _moves(t, [(1.0, 0.8), (8.0, 0.0), (15.0, 0.8), (22.0, 0.0)], 2.0)
    raise ValueError(f"[operator] motion = {name!r}: use one of {', '.join(MOTIONS)}")


@dataclass(frozen=True)
class OperatorConfig:
    """Scenario TOML table [operator]: model = "force" (the force profile) or "arm" (intended motion)."""

    model: str = "force"
    motion: str = "paper"
    K_h: float = 100.0   # N/m
    B_h: float = 10.0    # N s/m
    F_max: float = 50.0  # N

    def validate(self) -> None:
        problems = []
        if self.model not in ("force", "arm"):
            problems.append(f"model = {self.model!r}: use 'force' (the force profile) or 'arm' (intended motion)")
        if self.motion not in MOTIONS:
            problems.append(f"motion = {self.motion!r}: use one of {', '.join(MOTIONS)}")
        for k in ("K_h", "B_h", "F_max"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                problems.append(f"{k} = {v!r} must be a number >= 0")
        if not self.F_max > 0:
            problems.append("F_max must be > 0")
        if problems:
            raise ValueError("invalid [operator]: " + "; ".join(problems))


class Operator:
    """F_h(n) for the loop: the profile's value, or the arm's coupling to the master state now."""

    def __init__(self, cfg: OperatorConfig, force: np.ndarray, t: np.ndarray):
        self.cfg = cfg
        self.profile = np.asarray(force, float)
        if cfg.model == "arm":
            self.x_int, self.v_int = intended(cfg.motion, t)
        else:
            self.x_int = self.v_int = np.full(len(t), np.nan)

    def intended(self, n: int) -> float:
        """x_int(n): the intended hand position (NaN for a force profile)."""
        return float(self.x_int[n])

    def force(self, n: int, X_m: np.ndarray) -> float:
        c = self.cfg
        if c.model != "arm":
            return float(self.profile[n])
        F = c.K_h * (self.x_int[n] - float(X_m[0])) + c.B_h * (self.v_int[n] - float(X_m[1]))
        return float(min(max(F, -c.F_max), c.F_max))


def make(scen, t: np.ndarray | None = None) -> Operator:
    """The scenario's operator over its steps (t: the step times; the scenario's by default)."""
    if t is None:
        t = np.arange(scen.steps) * scen.Ts
    return Operator(scen.operator, scen.force(t), t)

