"""Bad input at the front door (issue 7, item 8): a one-line error and exit code 2 before any process
or Zenoh session starts; output folders that never clobber another run; `teleop run --force-csv`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from teleop.shared.cli import main
from teleop.shared.runtime.frontdoor import LOCK, OutDir

CLI = [sys.executable, "-m", "teleop.shared.cli"]


def _refused(capsys, argv: list[str], *words: str) -> str:
    """main(argv) exits 2 with exactly one stderr line holding words; returns the line."""
    t0 = time.time()
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse
        rc = e.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], lines[0]
    assert time.time() - t0 < 5  # nothing was started (no router, no children, no Zenoh)
    return lines[0]


@pytest.fixture
def out(tmp_path):
    o = tmp_path / "out"
    yield o
    assert not o.exists(), "the output folder was created: something started"


def _csv(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "f.csv"
    p.write_text(body)
    return p


@pytest.mark.parametrize("value", ["0", "-3", "abc", "nan", "inf"])
@pytest.mark.parametrize("cmd", ["run", "sim"])
def test_duration_must_be_positive(capsys, out, cmd, value):
    line = _refused(capsys, [cmd, "--duration", value, "--out", str(out)], "--duration", "> 0", repr(value))
    assert line.startswith(f"teleop {cmd}: error:")


def test_duration_shorter_than_a_period(capsys, out):
    _refused(capsys, ["run", "--duration", "0.01", "--out", str(out)], "shorter than one period")


@pytest.mark.parametrize("body,words", [
    ("[ms]\ndelai_s = 1\n", ("delai_s", "not a known key")),
    ("[xx]\n", ("unknown table",)),
    ("[ms\n", ("not valid TOML",)),
    ('[ms]\ndelay_s = 0.25\nloss = {kind = "bernoulli", p = 2.0}\n', ("[ms]",)),
])
def test_invalid_channel_config(capsys, out, tmp_path, body, words):
    cfg = tmp_path / "c.toml"
    cfg.write_text(body)
    _refused(capsys, ["run", "--channel-config", str(cfg), "--out", str(out)], "channel config", *words)


def test_missing_channel_config(capsys, out, tmp_path):
    _refused(capsys, ["run", "--channel-config", str(tmp_path / "none.toml"), "--out", str(out)], "cannot read")


@pytest.mark.parametrize("cmd", ["run", "sim"])
@pytest.mark.parametrize("body,words", [
    ("t,F_h\n", ("header but no rows",)),
    ("t,F_h\n\n\n", ("header but no rows",)),
    ("", ("empty",)),
    ("time,force\n0,1\n1,2\n", ("t,F_h", "time,force")),
    ("t,F_h\n0,0\n1,2e6\n", ("2e+06", "protocol's range")),
    ("t,F_h\n0,0\n1,-1e7\n", ("1e+07", "protocol's range")),
    ("t,F_h\n0,0\n1,nan\n", ("non-finite",)),
    ("t,F_h\n0,inf\n1,0\n", ("non-finite",)),
    ("t,F_h\n0,x\n1,0\n", ("numeric",)),
    ("t,F_h\n0,1\n", ("at least two rows",)),
])
def test_bad_force_csv(capsys, out, tmp_path, cmd, body, words):
    _refused(capsys, [cmd, "--force-csv", str(_csv(tmp_path, body)), "--out", str(out)], "force CSV", *words)


def test_no_channel_with_channel_options(capsys, out, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[ms]\ndelay_s = 1\n")
    _refused(capsys, ["run", "--no-channel", "--channel-config", str(cfg), "--out", str(out)], "--no-channel")
    _refused(capsys, ["run", "--no-channel", "--restart-channel-after", "2", "--out", str(out)], "--no-channel")


@pytest.mark.parametrize("argv,usage", [
    (["run", "--durration", "5"], "usage: teleop run"),
    (["sim", "--forse-csv", "x.csv"], "usage: teleop sim"),
    (["slave", "--scenaro", "paper-1"], "usage: teleop slave"),
])
def test_a_typo_shows_the_subcommands_usage(tmp_path, argv, usage):
    r = subprocess.run(CLI + argv, capture_output=True, text=True, timeout=60, check=False, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith(usage), r.stderr
    assert f"error: unrecognized arguments: {argv[1]}" in r.stderr.splitlines()[-1]
    assert not (tmp_path / "out").exists()


def test_given_out_holding_a_run_is_refused(capsys, tmp_path):
    o = tmp_path / "done"
    (o / "parts").mkdir(parents=True)
    (o / "summary.json").write_text("{}")
    _refused(capsys, ["run", "--duration", "1", "--out", str(o)], "already holds a run", "--overwrite")
    assert (o / "summary.json").exists()  # untouched


def test_out_dir_claims(tmp_path):
    base = tmp_path / "out"
    now = time.time()
    a = OutDir.claim(None, "paper-1", base=base, now=now)
    b = OutDir.claim(None, "paper-1", base=base, now=now)  # same second: a fresh folder all the same
    assert a.path != b.path and a.path.parent == b.path.parent == base
    assert a.path.name.startswith("run-paper-1-") and b.path.name == a.path.name + "-2"
    # a running run's folder is refused, even with --overwrite
    with pytest.raises(ValueError, match=f"in use by a running teleop run \\(pid {os.getpid()}\\)"):
        OutDir.claim(a.path, "paper-1", overwrite=True)
    a.close()
    (a.path / "parts").mkdir()
    (a.path / "parts" / "slave.json").write_text("{}")
    with pytest.raises(ValueError, match=r"already holds a run \(parts/\)"):
        OutDir.claim(a.path, "paper-1")
    c = OutDir.claim(a.path, "paper-1", overwrite=True)  # finished: --overwrite clears its results
    assert not (a.path / "parts").exists() and (a.path / LOCK).exists()
    c.close()
    b.close()
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(ValueError, match="is a file"):
        OutDir.claim(f, "x")
    d = OutDir.claim(tmp_path / "new" / "deep", "x")  # a given folder that does not exist yet
    assert d.path.is_dir()
    d.close()


def test_run_with_force_csv_in_a_fresh_folder(tmp_path):
    """--force-csv reaches the operator; the reference simulation uses the same force; a CSV shorter
    than the run is a one-line warning; without --out the run picks a fresh folder and says which."""
    csv = tmp_path / "push.csv"
    csv.write_text("t,F_h\n0,0\n0.5,0\n1.0,1.5\n2.0,-0.5\n2.5,0.25\n")
    r = subprocess.run(CLI + ["run", "--scenario", "fast", "--duration", "3", "--quiet", "--force-csv", str(csv)],
                       capture_output=True, text=True, timeout=150, check=False, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    warns = [ln for ln in r.stderr.splitlines() if "warning" in ln]
    assert len(warns) == 1 and "ends at t = 2.5 s" in warns[0] and "holds its last value, 0.25 N" in warns[0]
    chosen = [ln for ln in r.stderr.splitlines() if "writing to" in ln]
    assert len(chosen) == 1
    out = tmp_path / chosen[0].split("writing to ", 1)[1].strip()
    assert out.parent == tmp_path / "out" and out.name.startswith("run-fast-")
    s = json.loads((out / "summary.json").read_text())
    assert s["partial"] is False
    assert s["max_abs_diff_vs_sim_m"] <= 1e-6  # same force in the reference `simulate`
    F_h = np.load(out / "parts" / "operator.npz")["F_h"]
    t = np.arange(len(F_h)) * 0.05
    np.testing.assert_allclose(F_h, np.interp(t, [0, 0.5, 1.0, 2.0, 2.5], [0, 0, 1.5, -0.5, 0.25]), atol=1e-12)
    assert json.loads((out / "parts" / "operator.json").read_text())["force"] == "csv:push.csv"
    # `teleop sim` with the same CSV warns the same way
    r2 = subprocess.run(CLI + ["sim", "--scenario", "fast", "--duration", "3", "--force-csv", str(csv),
                               "--no-figure", "--no-recording", "--out", str(tmp_path / "sim")],
                        capture_output=True, text=True, timeout=60, check=False)
    assert r2.returncode == 0, r2.stderr
    assert [ln for ln in r2.stderr.splitlines() if ln.strip()] == [warns[0].replace("teleop run", "teleop sim")]


def test_another_platform_is_one_line_not_a_traceback(capsys):
    from teleop.shared.cli import main

    assert main(["sim", "--scenario", "paper-1"], platform="darwin") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Linux only" in err and "darwin" in err
