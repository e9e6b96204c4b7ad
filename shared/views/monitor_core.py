"""The monitor's pure parts: live tracking error by step index, the spatial scene's geometry and
the text panels. No Rerun, no sockets, no clock (shared/views/monitor.py wires them).

Step alignment (docs/protocol.md): sample k carries the sender's state after step k-1, which is
index k of the processes' traces; the operator's telemetry row n carries x_m at trace index n, the
slave's row n x_s, x̂_m (the prediction of x_m at n) and x_m(n - d) as played out. So
x_s(k) - x_m(k) pairs sm/tx sample k with ms/tx sample k, and x_m(k) - x̂_m(k) pairs ms/tx sample k
with the slave's telemetry row k: the same pairs as summary.json's traces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class TrackingMatcher:
    """Pairs x_m(k), x_s(k) and x̂_m(k) by step k as they arrive, in any order.

    Each ``master/slave/prediction`` call returns what became computable: ``("error", k, x_s - x_m)``
    and ``("prediction_error", k, x_m - x̂_m)``; duplicates of a step count once. A step waits at
    most ``window`` steps behind the newest one (memory stays bounded)."""

    window: int = 20000
    _x_m: dict[int, float] = field(default_factory=dict)
    _x_s: dict[int, float] = field(default_factory=dict)   # waiting for x_m
    _pred: dict[int, float] = field(default_factory=dict)  # waiting for x_m
    _done_s: set[int] = field(default_factory=set)
    _done_p: set[int] = field(default_factory=set)
    _newest: int = 0
    n: int = 0
    sum_sq: float = 0.0
    max_abs: float = 0.0
    n_pred: int = 0
    sum_sq_pred: float = 0.0

    @property
    def rms(self) -> float:
        return math.sqrt(self.sum_sq / self.n) if self.n else math.nan

    @property
    def rms_pred(self) -> float:
        return math.sqrt(self.sum_sq_pred / self.n_pred) if self.n_pred else math.nan

    def master(self, k: int, x_m: float) -> list[tuple[str, int, float]]:
        if k in self._x_m:
            return []
        self._x_m[k] = x_m
        out = []
        if (x_s := self._x_s.pop(k, None)) is not None:
            out.append(self._error(k, x_s - x_m))
        if (x_hat := self._pred.pop(k, None)) is not None:
            out.append(self._pred_error(k, x_m - x_hat))
        self._trim(k)
        return out

    def slave(self, k: int, x_s: float) -> list[tuple[str, int, float]]:
        if k in self._done_s or k in self._x_s:
            return []
        if k in self._x_m:
            return [self._error(k, x_s - self._x_m[k])]
        self._x_s[k] = x_s
        self._trim(k)
        return []

    def prediction(self, k: int, x_hat: float) -> list[tuple[str, int, float]]:
        if not math.isfinite(x_hat) or k in self._done_p or k in self._pred:
            return []
        if k in self._x_m:
            return [self._pred_error(k, self._x_m[k] - x_hat)]
        self._pred[k] = x_hat
        self._trim(k)
        return []

    def _error(self, k: int, e: float) -> tuple[str, int, float]:
        self._done_s.add(k)
        self.n += 1
        self.sum_sq += e * e
        self.max_abs = max(self.max_abs, abs(e))
        return ("error", k, e)

    def _pred_error(self, k: int, e: float) -> tuple[str, int, float]:
        self._done_p.add(k)
        self.n_pred += 1
        self.sum_sq_pred += e * e
        return ("prediction_error", k, e)

    def _trim(self, k: int) -> None:
        if k <= self._newest:
            return
        self._newest = k
        if k % 1000 == 0:  # amortised: forget what is more than window steps old
            lo = k - self.window
            for d in (self._x_m, self._x_s, self._pred):
                for j in [j for j in d if j < lo]:
                    del d[j]
            for st in (self._done_s, self._done_p):
                st.difference_update([j for j in st if j < lo])


# ------------------------------------------------------------------------------ scene geometry

# m: the two rails. Rerun's 2D view has y pointing DOWN (image convention), so the master's rail at
# y < 0 is the top one on screen and the slave's at y > 0 the bottom one, as the panel title says.
RAIL_Y = {"master": -0.2, "slave": 0.2}
SCENE_Y = (-0.45, 0.45)  # m: the scene's fixed vertical bounds (both rails, boxes, arrows and labels)
BOX = (0.06, 0.09)  # m: width, height of the handle and the tool


@dataclass(frozen=True)
class SceneScale:
    """Force arrows in m per N (one scale for every force, so lengths compare) and the rail extent."""

    m_per_N: float
    rail_m: float

    @classmethod
    def for_forces(cls, F_max_N: float, rail_m: float = 0.5) -> SceneScale:
        # the largest operator force draws as 0.15 m: visible, never longer than the rails are apart
        return cls(0.15 / F_max_N if F_max_N > 0 else 0.05, rail_m)


@dataclass(frozen=True)
class Workspace:
    """The scene's fixed visual bounds in metres (docs/rerun.md "Scene"): x from the range the
    scenario's motion reaches (x_m, x_s, x̂_m of ``teleop sim``) and the spring's anchor at 0, plus a
    margin for the box labels; y the two rails (SCENE_Y)."""

    x: tuple[float, float]
    y: tuple[float, float] = SCENE_Y

    MARGIN_M = 0.25  # m each side: the half-box and the label "master +0.000 m" stay inside the frame

    @classmethod
    def around(cls, lo: float, hi: float) -> Workspace:
        lo, hi = min(lo, 0.0), max(hi, 0.0)  # the anchor at x = 0 is always in view
        if not (math.isfinite(lo) and math.isfinite(hi)):
            lo, hi = -0.5, 0.5
        return cls((lo - cls.MARGIN_M, hi + cls.MARGIN_M))

    def holds(self, x: float) -> bool:
        """Whether a device at x is in view with its label (the margin kept)."""
        return self.x[0] + 0.5 * self.MARGIN_M <= x <= self.x[1] - 0.5 * self.MARGIN_M

    def grown(self, x: float) -> Workspace:
        """The bounds grown to hold x (the motion left the scenario's range: a live run's override)."""
        lo, hi = self.x[0] + self.MARGIN_M, self.x[1] - self.MARGIN_M
        span = max(hi - lo, 0.2)
        return Workspace.around(min(lo, x - 0.25 * span), max(hi, x + 0.25 * span))

    @property
    def rail(self) -> tuple[float, float]:
        """The rails' extent: the workspace less half the margin at each end."""
        return (self.x[0] + 0.5 * self.MARGIN_M, self.x[1] - 0.5 * self.MARGIN_M)


def spring(x_tool: float, y: float, coils: int = 8, amp: float = 0.015) -> np.ndarray:
    """Zig-zag polyline of the environment spring from its anchor at the origin to the tool (eq. 3:
    F_e = B v + K x pulls the tool back to x = 0)."""
    xs = np.linspace(0.0, x_tool, 2 * coils + 3)
    ys = np.full_like(xs, y)
    ys[1:-1] += amp * np.where(np.arange(1, len(xs) - 1) % 2, 1.0, -1.0)
    ys[1] = ys[-2] = y  # straight ends
    return np.column_stack([xs, ys])


def force_color(F: float, F_ref: float) -> tuple[int, int, int]:
    """Green (no force) to red (|F| >= F_ref)."""
    a = min(abs(F) / F_ref, 1.0) if F_ref > 0 else 0.0
    return (round(70 + a * 170), round(200 - a * 130), round(90 - a * 20))


def scene_items(m: dict[str, float], s: dict[str, float], sc: SceneScale) -> dict[str, dict[str, Any]]:
    """What to draw at one step, in metres: entity -> arguments (boxes, arrows, strips).

    m: the operator's row (x_m, F_h, F_e_felt); s: the slave's row (x_s, x_m_rx, x_m_pred, F_e)."""
    ym, ys = RAIL_Y["master"], RAIL_Y["slave"]
    w, h = BOX
    out: dict[str, dict[str, Any]] = {}

    def fin(d: dict[str, float], k: str) -> float | None:
        v = d.get(k)
        return v if v is not None and math.isfinite(v) else None

    x_m, x_s = fin(m, "x_m"), fin(s, "x_s")
    if x_m is not None:
        out["master"] = {"kind": "box", "center": (x_m, ym), "size": (w, h), "label": f"master {x_m:+.3f} m"}
        arrows = []
        for name, key, dy in (("F_h", "F_h", 0.012), ("F_e felt", "F_e_felt", -0.012)):
            F = fin(m, key)
            if F is not None:
                arrows.append(((x_m, ym + h / 2 + 0.01 + dy), (F * sc.m_per_N, 0.0), f"{name} {F:+.2f} N"))
        out["master_forces"] = {"kind": "arrows", "arrows": arrows}
    if x_s is not None:
        out["slave"] = {"kind": "box", "center": (x_s, ys), "size": (w, h), "label": f"slave {x_s:+.3f} m"}
        F_e = fin(s, "F_e")
        if F_e is not None:
            out["environment"] = {"kind": "strip", "points": spring(x_s, ys), "F_e": F_e}
            out["slave_forces"] = {"kind": "arrows", "arrows": [
                ((x_s, ys - h / 2 - 0.015), (F_e * sc.m_per_N, 0.0), f"F_e {F_e:+.2f} N")]}
    for key, ent, lab in (("x_m_rx", "master_received", "x_m(t-h) received"),
                          ("x_m_pred", "master_predicted", "x̂_m predicted")):
        v = fin(s, key)
        if v is not None:
            out[ent] = {"kind": "box", "center": (v, ys), "size": (w * 0.8, h * 1.3), "label": lab}
    return out


def scenario_markdown(scen: Any) -> str:
    """The text panel: the scenario and its parameters (paper symbols); a list, readable when narrow."""
    d, p = scen.dgpc, scen.plant
    lines = [f"## {scen.name}", "", scen.description or "", "",
             f"- duration **{scen.duration:g} s** ({scen.steps} steps), Ts **{scen.Ts * 1e3:g} ms**",
             f"- delay m→s / s→m: **{scen.delay_ms:g} s / {scen.delay_sm:g} s** (h)"
             + (", the channel {:g} s / {:g} s by default".format(*scen.channel_delays)
                if getattr(scen, "transport_margin", 0.0) else ""),
             f"- controller **{scen.controller}**, placement {d.placement}, scaling {d.scaling}",
             f"- H_w = {d.Hw}, H_p = {d.Hp}, H_u = {d.Hu}, Q = {d.Q:g}, R = {d.R:g}"]
    for part in ("master", "slave", "env"):
        mp = getattr(p, part, None)
        if mp is not None:
            lines.append(f"- {part}: M = {mp.M:g} kg, B = {mp.B:g} N·s/m, K = {mp.K:g} N/m")
    lines.append(f"- operator force: {getattr(scen.force, 'name', scen.force)}")
    return "\n".join(lines)


def metrics_markdown(m: dict[str, Any], final: bool) -> str:
    """The metrics panel, a list; ``m`` holds None for what is not known (yet)."""

    def mm(v: Any) -> str:
        return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{1e3 * v:.2f} mm"

    def num(v: Any, unit: str = "") -> str:
        return "–" if v is None else (f"{v:.3g}{unit}" if isinstance(v, float) else f"{v}{unit}")

    rows = ["## Final metrics (run ended)" if final else "## Metrics so far", "",
            f"- RMS tracking error x_s − x_m: **{mm(m.get('rms_error_m'))}** over {num(m.get('steps'))} steps",
            f"- max |x_s − x_m|: {mm(m.get('max_error_m'))}",
            f"- RMS prediction error x_m − x̂_m: {mm(m.get('rms_prediction_error_m'))}"]
    if m.get("max_abs_diff_vs_sim_m") is not None:
        rows.append(f"- max |x_s − x_s(teleop sim)|: **{num(m['max_abs_diff_vs_sim_m'], ' m')}**")
    for d, arrow in (("ms", "m→s"), ("sm", "s→m")):
        rows.append(f"- {arrow} late / lost: {num(m.get(f'{d}_late'))} / {num(m.get(f'{d}_lost'))}")
    for r in ("operator", "slave"):
        rows.append(f"- {r}: missed deadlines {num(m.get(f'{r}_missed'))}, period error p99 "
                    f"{num(m.get(f'{r}_p99_ms'), ' ms')}")
    if m.get("telemetry_gaps"):
        rows.append(f"- telemetry messages missed: {m['telemetry_gaps']}")
    return "\n".join(rows)
