"""Operator force profiles F_h(t). The paper only says "non constant operator forces"; these are
our named profiles (docs/paper-choices.md), plus CSV files with columns t,F_h (s, N), linearly
interpolated and held at both ends."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def _smoothstep(t: np.ndarray, t0: float, rise: float) -> np.ndarray:
    """Raised-cosine step from 0 to 1 over [t0, t0 + rise]."""
    x = np.clip((t - t0) / rise, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def _steps(t: np.ndarray, events: list[tuple[float, float]], rise: float) -> np.ndarray:
    out = np.zeros_like(t, dtype=float)
    level = 0.0
    for t0, new in events:
        out += (new - level) * _smoothstep(t, t0, rise)
        level = new
    return out


@dataclass(frozen=True)
class ForceProfile:
    """A named profile or a CSV table. Call it with an array of times (s)."""

    name: str
    table: tuple[tuple[float, ...], tuple[float, ...]] | None = None

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.table is not None:
            return np.interp(t, np.asarray(self.table[0]), np.asarray(self.table[1]))
        return PROFILES[self.name](t)

    @classmethod
    def named(cls, name: str) -> ForceProfile:
        if name not in PROFILES:
            raise ValueError(f"unknown force profile {name!r}; choose one of {sorted(PROFILES)} or give a CSV")
        return cls(name)

    @classmethod
    def from_csv(cls, path: str | Path) -> ForceProfile:
        path = Path(path)
        try:
            with path.open(newline="") as fh:
                rows = list(csv.DictReader(fh))
        except OSError as exc:
            raise ValueError(f"force CSV {path}: cannot read ({exc.strerror})") from exc
        if not rows or rows[0].keys() is None or not {"t", "F_h"} <= set(rows[0].keys()):
            raise ValueError(f"force CSV {path}: needs a header with columns 't,F_h' (seconds, newtons)")
        try:
            t = np.array([float(r["t"]) for r in rows])
            f = np.array([float(r["F_h"]) for r in rows])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"force CSV {path}: every row needs numeric t and F_h ({exc})") from exc
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(f))):
            raise ValueError(f"force CSV {path}: non-finite value")
        if len(t) < 2 or np.any(np.diff(t) <= 0):
            raise ValueError(f"force CSV {path}: t must be strictly increasing with at least two rows")
        return cls(f"csv:{path.name}", (tuple(t), tuple(f)))


PROFILES = {
    # Smooth pushes and pulls of different sizes and lengths: the default, used by paper-1/paper-2.
    "paper": lambda t: _steps(t, [(1.0, 1.0), (9.0, -0.6), (16.0, 0.8), (23.0, 0.2), (30.0, -0.4),
                                  (35.0, 0.0)], rise=1.5),
    "sine": lambda t: 1.0 * np.sin(2 * np.pi * 0.1 * t) + 0.3 * np.sin(2 * np.pi * 0.27 * t),
    "step": lambda t: (t >= 1.0).astype(float),
    "zero": lambda t: np.zeros_like(t),
    "chirp": lambda t: np.sin(2 * np.pi * (0.02 * t + 0.004 * t**2)),
}
