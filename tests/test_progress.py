"""The progress bars of the long commands (shared/views/progress.py): quiet when piped or with --quiet,
a count when drawn; and `teleop tune` wired to them (the bar on stderr only when asked for)."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from teleop.shared.views import progress as pg

CLI = [sys.executable, "-m", "teleop.shared.cli"]


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def _no_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("TELEOP_PROGRESS", raising=False)


def test_piped_it_writes_nothing_and_passes_the_items_through() -> None:
    s = io.StringIO()  # not a terminal, as in tests and CI
    assert list(pg.progress(range(7), desc="x", stream=s)) == list(range(7))
    with pg.counter(5, "y", stream=s) as bar:
        bar.update(5)
    assert s.getvalue() == ""


def test_on_a_terminal_it_draws_a_count_unless_quiet() -> None:
    t = _Tty()
    assert list(pg.progress(iter(range(12)), total=12, desc="teleop tune", stream=t, unit="design")) == list(range(12))
    out = t.getvalue()
    assert "teleop tune" in out and "12/12" in out and "design" in out, out
    q = _Tty()
    assert list(pg.progress(range(3), stream=q, quiet=True)) == [0, 1, 2] and q.getvalue() == ""


def test_forced_on_it_counts_the_pieces_and_notes_keep_their_lines() -> None:
    s = io.StringIO()
    with pg.counter(10, "fault matrix", stream=s, force=True, unit="row") as bar:
        for n in (3, 3, 4):
            bar.update(n)
        pg.note("row A ...", stream=s)
    out = s.getvalue()
    assert re.search(r"fault matrix.*10/10", out), out
    assert "row A ...\n" in out


def test_the_environment_forces_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TELEOP_PROGRESS", "1")
    assert pg.enabled(stream=io.StringIO())
    monkeypatch.setenv("TELEOP_PROGRESS", "0")
    assert not pg.enabled(stream=_Tty())


def _tune(tmp: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + ["tune", "--R", "0.25,1", "--Hp", "10", "--Hw", "5", "--Hu", "6", "--delay-ratio", "1",
                                 "--mass-ratio", "1", "--workers", "1", "--out", str(tmp)],
                          capture_output=True, text=True, timeout=300, check=False, env=env)


def test_teleop_tune_is_quiet_piped_and_counts_designs_when_forced(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "TELEOP_PROGRESS"}
    piped = _tune(tmp_path / "a", env)
    assert piped.returncode == 0, piped.stderr
    assert "teleop tune" not in piped.stderr and "design/s" not in piped.stderr, piped.stderr
    forced = _tune(tmp_path / "b", env | {"TELEOP_PROGRESS": "1"})
    assert forced.returncode == 0, forced.stderr
    assert re.search(r"teleop tune: 100%.*2/2", forced.stderr), forced.stderr
    assert piped.stdout.splitlines()[-1] == forced.stdout.splitlines()[-1].replace("/b/", "/a/")  # stdout as before
