"""The channel's host steps its wall clock +2.5 s and back mid-run (libfaketime, the recipe of
tests/test_clockstep.py: CLOCK_MONOTONIC real): the channel schedules its forwards on the monotonic
clock, so neither step bursts (copies forwarded before their emulated delay) nor stalls (held 2.5 s)
the forwards, and the run reproduces simulation exactly. `pytest -s` prints the measured numbers."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from launch import run_roles
from teleop.shared.commands.orchestrate import free_port
from test_clockstep import faketime_prefix, write_shift

STEP = 2.5
DELAY = 0.25  # scenario `fast`: 0.25 s each way


def _shift_later(rc: Path, parts: Path, shifts: list[tuple[float, str]]) -> threading.Thread:
    """Writes the shifts at the given seconds after the channel has logged its start (its journal line)."""
    def run() -> None:
        log = parts / "channel.log"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (log.exists() and "clock offset" in log.read_text()):
            time.sleep(0.05)
        t0 = time.monotonic()
        for at, shift in shifts:
            time.sleep(max(0.0, t0 + at - time.monotonic()))
            write_shift(rc, shift)
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_wall_clock_steps_on_the_channel_host_neither_burst_nor_stall(tmp_path: Path) -> None:
    rc = tmp_path / "faketime.rc"
    prefix = faketime_prefix(rc)
    if prefix is None:
        pytest.skip("libfaketime is not installed (apt-get install faketime)")
    port = free_port()
    shifter = _shift_later(rc, tmp_path / "out" / "parts", [(3.0, f"+{STEP}"), (6.0, "+0")])
    s = run_roles(tmp_path, router_listen=f"tcp/127.0.0.1:{port}", connect=f"tcp/127.0.0.1:{port}",
                  name="chstep", scenario="fast", duration=10.0, prefix={"channel": prefix})
    shifter.join(1)
    doc = json.loads((s["_parts"] / "channel.json").read_text())
    for name, d in doc["directions"].items():
        # the steps happened during the run: the channel's tracker saw both (its own wall clock)
        assert d["clock"]["steps_detected"] == 2, (name, d["clock"])
        print(f"\nchannel {name}: forward error max {d['forward_error_ms']['max']:.2f} ms, local steps held "
              f"{d.get('local_clock_steps_held')} (the rest re-based before the next offset update)")
    # what the receivers measured (their clocks are not stepped): no copy came early (a burst) or a
    # step late (a stall); nothing late for its playout
    for role, key in (("_slave", "master_in"), ("_operator", "feedback")):
        rx = s[role][key]
        dl = rx["delay"]
        print(f"{key}: delay min {dl['min'] * 1e3:.2f} ms max {dl['max'] * 1e3:.2f} ms over {dl['n']} samples "
              f"(emulated {DELAY * 1e3:.0f} ms); late {rx['late']}, lost {rx['lost']}")
        assert dl["min"] > DELAY - 0.002 and dl["max"] < DELAY + 0.03, (key, dl)
        assert rx["late"] == 0 and rx["lost"] == 0, (key, rx["late"], rx["lost"])
    assert s["max_abs_diff_vs_sim_m"] == 0.0


def test_sender_to_monotonic_holds_across_a_local_step_until_the_tracker_rebases() -> None:
    from teleop.shared.runtime.rt import SenderToMonotonic

    m = SenderToMonotonic()
    o, d = 0.010, 1000.0  # local wall - sender wall; local wall - monotonic
    assert m.update(o, d, 0.0) == pytest.approx(o - d)
    assert m.update(o + 1e-4, d + 1e-4, 0.25) == pytest.approx(o - d)  # a slew moves both: followed
    # the local wall steps +2.5 s: d moves now, the tracker's o a re-base later; q is held meanwhile
    assert m.update(o, d + 2.5, 0.5) == pytest.approx(o - d) and m.holds == 1
    assert m.update(o, d + 2.5, 0.75) == pytest.approx(o - d) and m.holds == 1
    assert m.update(o + 2.5, d + 2.5, 1.0) == pytest.approx(o - d)  # re-based: agrees again, taken
    assert m.update(o + 2.5 + 3e-3, d + 2.5, 1.25) == pytest.approx(o - d + 3e-3)  # new estimates followed
    # the sender's clock steps (d does not move): the tracker's new offset is taken at once
    assert m.update(o + 1.5, d + 2.5, 1.5) == pytest.approx(o + 1.5 - d - 2.5) and m.holds == 1
    # a tracker that never re-bases: the hold ends after hold_max_s, counted
    q = m.update(o + 1.5, d + 5.0, 2.0)
    assert m.update(o + 1.5, d + 5.0, 2.0 + m.hold_max_s + 0.1) == pytest.approx(o + 1.5 - d - 5.0) != q
    assert m.holds == 2 and m.held_too_long == 1
