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
        """Columns t,F_h (seconds, newtons), at least two rows, t strictly increasing, every force
        finite and within the wire protocol's range (protocol.MAX_ABS_FORCE). One-line ValueErrors."""
        from .protocol import MAX_ABS_FORCE

        path = Path(path)
        try:
            with path.open(newline="") as fh:
                reader = csv.reader(fh)
                header = next(reader, None)
                rows = [r for r in reader if any(c.strip() for c in r)]  # blank lines are not rows
        except OSError as exc:
            raise ValueError(f"force CSV {path}: cannot read ({exc.strerror})") from exc
        except (csv.Error, UnicodeDecodeError) as exc:
            raise ValueError(f"force CSV {path}: not a CSV file ({exc})") from exc
        names = [c.strip() for c in header or []]
        if not any(names):
            raise ValueError(f"force CSV {path}: empty; needs a header 't,F_h' (seconds, newtons) and rows")
        if not {"t", "F_h"} <= set(names):
            raise ValueError(f"force CSV {path}: needs a header with columns 't,F_h' (seconds, newtons), "
                             f"found {','.join(names)!r}")
        if not rows:
            raise ValueError(f"force CSV {path}: has the header but no rows; add at least two rows 't,F_h'")
        it, iF = names.index("t"), names.index("F_h")
        try:
            t = np.array([float(r[it]) for r in rows])
            f = np.array([float(r[iF]) for r in rows])
        except (IndexError, ValueError) as exc:
            raise ValueError(f"force CSV {path}: every row needs numeric t and F_h ({exc})") from exc
        bad = ~(np.isfinite(t) & np.isfinite(f))
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"force CSV {path}: non-finite value in data row {i + 1} (t={rows[i][it].strip()}, "
                             f"F_h={rows[i][iF].strip()})")
        if len(t) < 2 or np.any(np.diff(t) <= 0):
            raise ValueError(f"force CSV {path}: t must be strictly increasing with at least two rows")
        if np.any(np.abs(f) > MAX_ABS_FORCE):
            i = int(np.argmax(np.abs(f) > MAX_ABS_FORCE))
            raise ValueError(f"force CSV {path}: |F_h| = {abs(f[i]):g} N at t = {t[i]:g} s is beyond the "
                             f"protocol's range of {MAX_ABS_FORCE:g} N")
        return cls(f"csv:{path.name}", (tuple(t.tolist()), tuple(f.tolist())))

    def shortfall(self, duration: float, Ts: float) -> str | None:
        """For a CSV table that ends before the run's last step: a one-line note of what happens after
        its end (the last value is held); None when it covers the run or is a named profile."""
        if self.table is None:
            return None
        t_last, t_run = self.table[0][-1], (round(duration / Ts) - 1) * Ts
        if t_last >= t_run - 1e-9:
            return None
        return (f"force {self.name.removeprefix('csv:')} ends at t = {t_last:g} s, before the run's last "
                f"step at {t_run:g} s: F_h holds its last value, {self.table[1][-1]:g} N, from there on")

PROFILES = {
    # Smooth pushes and pulls of different sizes and lengths: the default, used by paper-1/paper-2.
    "paper": lambda t: _steps(t, [(1.0, 1.0), (9.0, -0.6), (16.0, 0.8), (23.0, 0.2), (30.0, -0.4),
                                  (35.0, 0.0)], rise=1.5),
    "sine": lambda t: 1.0 * np.sin(2 * np.pi * 0.1 * t) + 0.3 * np.sin(2 * np.pi * 0.27 * t),
    "step": lambda t: (t >= 1.0).astype(float),
    "zero": lambda t: np.zeros_like(t),
    "chirp": lambda t: np.sin(2 * np.pi * (0.02 * t + 0.004 * t**2)),
}
