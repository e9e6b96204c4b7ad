"""Result figure: a real PNG with the expected panels, labels and legends."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from teleop.shared.views.figure import make_figure


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def _traces(n: int = 801, Ts: float = 0.05) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    t = np.arange(n) * Ts
    x_m = 0.3 * np.sin(2 * np.pi * 0.08 * t)
    d = round(1.0 / Ts)
    x_m_delayed = np.concatenate([np.full(d, np.nan), x_m[:-d]])
    x_s = 0.3 * np.sin(2 * np.pi * 0.08 * (t - 1.1))
    return t, {
        "x_m": x_m, "x_s": x_s, "x_m_pred": 0.3 * np.sin(2 * np.pi * 0.08 * (t - 0.1)),
        "x_m_delayed": x_m_delayed, "F_h": np.sign(np.sin(0.3 * t)), "F_e": 0.1 * x_s,
        "F_e_felt": np.concatenate([np.zeros(d), 0.1 * x_s[:-d]]), "error": x_s - x_m,
    }


def test_full_figure(tmp_path: Path) -> None:
    t, tr = _traces()
    path = tmp_path / "out" / "fig3.png"
    fig = make_figure(t, tr, path, "Simulation 1 of the DGPC", h=1.0)
    w, h = _png_size(path)
    assert 1500 <= w <= 4000 and 1500 <= h <= 5000  # ~300 dpi at a journal column-and-a-half width
    assert 50_000 < path.stat().st_size < 5_000_000

    axes = fig.axes
    assert [a.get_ylabel() for a in axes] == ["position (m)", "force (N)", "tracking error (mm)"]
    assert axes[-1].get_xlabel() == "time (s)"
    assert all(a.get_xlabel() == "" for a in axes[:-1])  # shared time axis, labelled once
    assert fig.get_suptitle() == "Simulation 1 of the DGPC"
    legends = [[x.get_text() for x in a.get_legend().get_texts()] for a in axes]
    assert legends[0] == ["master $x_m$", "slave $x_s$", "prediction $\\hat{x}_m$",
                          "delayed $x_m(t-1\\,\\mathrm{s})$"]
    assert legends[1] == ["operator $F_h$", "$F_e$ felt at operator", "$F_e$ at slave"]
    styles = {ln.get_label(): ln.get_linestyle() for ln in axes[0].get_lines()}
    assert styles["prediction $\\hat{x}_m$"] == "--" and styles["delayed $x_m(t-1\\,\\mathrm{s})$"] == ":"
    err = next(ln for ln in axes[2].get_lines() if ln.get_label() == "$x_s - x_m$")
    np.testing.assert_allclose(err.get_ydata(), 1e3 * tr["error"])  # plotted in mm


def test_missing_keys_are_skipped(tmp_path: Path) -> None:
    t, tr = _traces(200)
    fig = make_figure(t, {"x_m": tr["x_m"], "x_s": tr["x_s"]}, tmp_path / "p.png", "positions only")
    # no force panel; the tracking error is derived from x_s - x_m
    assert [a.get_ylabel() for a in fig.axes] == ["position (m)", "tracking error (mm)"]
    fig = make_figure(t, {"F_h": tr["F_h"], "u_s": tr["F_h"]}, tmp_path / "f.png", "forces")
    assert [a.get_ylabel() for a in fig.axes] == ["force (N)", "command (N)"]


def test_bad_input(tmp_path: Path) -> None:
    t, tr = _traces(100)
    with pytest.raises(ValueError, match="no plottable"):
        make_figure(t, {"unknown": tr["x_m"]}, tmp_path / "x.png", "nothing")
    with pytest.raises(ValueError, match="shape"):
        make_figure(t, {"x_m": tr["x_m"][:-1]}, tmp_path / "x.png", "bad")
