"""Paper-style result figure (the analogue of figures 3-4 of the DGPC paper), written as a PNG.

Uses matplotlib's object API with the Agg canvas and never pyplot, so no global backend is set and it
works headless and from any thread.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib as mpl
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

KEYS = ("x_m", "x_s", "x_m_pred", "x_m_delayed", "F_h", "F_e", "F_e_felt", "error", "u_s")

# Same color meaning as the Rerun blueprint (master blue, slave orange), print-friendly shades.
MASTER = "#1f77b4"
SLAVE = "#ff7f0e"
PRED = "#2ca02c"
DELAYED = "#7f7f7f"
FELT = "#d62728"
ERROR = "#d62728"
COMMAND = "#9467bd"

_STYLE = {
    "font.size": 10,
    "axes.labelsize": 10,
    "axes.titlesize": 11,
    "legend.fontsize": 9,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "lines.linewidth": 1.4,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "savefig.dpi": 300,
}


def _fmt_s(h: float) -> str:
    return f"{h:g}\\,\\mathrm{{s}}"


def _legend(ax: Axes) -> None:
    # Legend in one row above the axes: never hides data, unlike loc="best".
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=len(handles),
                  frameon=False, borderaxespad=0.2, handlelength=2.4, columnspacing=1.2)


def _positions(ax: Axes, t: np.ndarray, tr: dict[str, np.ndarray], h: float | None) -> None:
    if "x_m" in tr:
        ax.plot(t, tr["x_m"], color=MASTER, label="master $x_m$")
    if "x_s" in tr:
        ax.plot(t, tr["x_s"], color=SLAVE, label="slave $x_s$")
    if "x_m_pred" in tr:
        ax.plot(t, tr["x_m_pred"], color=PRED, ls="--", lw=1.2, label="prediction $\\hat{x}_m$")
    if "x_m_delayed" in tr:
        lab = f"delayed $x_m(t-{_fmt_s(h)})$" if h is not None else "delayed $x_m(t-h)$"
        ax.plot(t, tr["x_m_delayed"], color=DELAYED, ls=":", lw=1.4, label=lab)
    ax.set_ylabel("position (m)")


def _forces(ax: Axes, t: np.ndarray, tr: dict[str, np.ndarray], h: float | None) -> None:
    if "F_h" in tr:
        ax.plot(t, tr["F_h"], color=MASTER, label="operator $F_h$")
    if "F_e_felt" in tr:
        ax.plot(t, tr["F_e_felt"], color=FELT, label="$F_e$ felt at operator")
    if "F_e" in tr:
        ax.plot(t, tr["F_e"], color=SLAVE, ls="--", lw=1.0, label="$F_e$ at slave")
    ax.set_ylabel("force (N)")


def _error(ax: Axes, t: np.ndarray, tr: dict[str, np.ndarray], h: float | None) -> None:
    ax.plot(t, 1e3 * tr["error"], color=ERROR, label="$x_s - x_m$")
    ax.axhline(0.0, color="k", lw=0.6, alpha=0.6)
    ax.set_ylabel("tracking error (mm)")


def _command(ax: Axes, t: np.ndarray, tr: dict[str, np.ndarray], h: float | None) -> None:
    ax.plot(t, tr["u_s"], color=COMMAND, label="slave command $u_s$")
    ax.set_ylabel("command (N)")


# panel: (the traces that call for it, how it is drawn, its relative height), top to bottom
_PANELS = {
    "pos": (("x_m", "x_s", "x_m_pred", "x_m_delayed"), _positions, 1.5),
    "force": (("F_h", "F_e_felt", "F_e"), _forces, 1.0),
    "error": (("error",), _error, 1.0),
    "cmd": (("u_s",), _command, 0.9),
}


def _checked_traces(t: np.ndarray, traces: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    tr = {k: np.asarray(v, dtype=float) for k, v in traces.items() if k in KEYS and v is not None}
    for k, v in tr.items():
        if v.shape != t.shape:
            raise ValueError(f"trace {k!r} has shape {v.shape}, time has {t.shape}")
    if "error" not in tr and "x_s" in tr and "x_m" in tr:
        tr["error"] = tr["x_s"] - tr["x_m"]
    return tr


def make_figure(t: np.ndarray, traces: Mapping[str, np.ndarray], path: Path, title: str,
                h: float | None = None) -> Figure:
    """Plot positions, forces felt at the operator and tracking error against time; save a 300 dpi PNG.

    ``traces`` keys among ``KEYS``; missing keys are skipped (the tracking error is computed from
    ``x_s - x_m`` when ``error`` is absent; a slave-command panel is added when ``u_s`` is given).
    ``h`` (s) is the delay shown in the label of ``x_m_delayed``: ``x_m(t - h)``.
    Returns the Figure (for inspection in tests); the file is written to ``path``.
    """
    t = np.asarray(t, dtype=float)
    tr = _checked_traces(t, traces)
    panels = [name for name, (keys, _, _) in _PANELS.items() if any(k in tr for k in keys)]
    if not panels:
        raise ValueError(f"no plottable traces; expected some of {KEYS}")

    with mpl.rc_context(_STYLE):
        heights = {name: height for name, (_, _, height) in _PANELS.items()}
        fig = Figure(figsize=(7.0, 1.2 + 1.9 * sum(heights[p] for p in panels)), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False,
                            gridspec_kw={"height_ratios": [heights[p] for p in panels]})[:, 0]
        for ax, panel in zip(axes, panels, strict=True):
            _PANELS[panel][1](ax, t, tr, h)
            _legend(ax)
        axes[-1].set_xlabel("time (s)")
        if len(t):
            axes[-1].set_xlim(t[0], t[-1])
        fig.suptitle(title)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, format="png", dpi=300)
    return fig
