"""Runs that survive crashes (issue 7, item 5): real `teleop run` processes over real Zenoh on
loopback, killed in the middle. Short runs (paper-1, 8-10 s); generous timing bounds."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from teleop.shared.commands.orchestrate import EXIT_CRASHED
from teleop.shared.runtime.procs import stop_process

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc, PR_SET_PDEATHSIG")

CLI = [sys.executable, "-m", "teleop.shared.cli"]
TS = 0.05  # paper-1


class Run:
    """`teleop run` in the background; its stderr lines with their arrival times."""

    def __init__(self, tmp: Path, name: str, duration: float = 8, *extra: str):
        self.out = tmp / "out"
        self.name = f"{name}{os.getpid()}"
        self.p = subprocess.Popen(CLI + ["run", "--scenario", "paper-1", "--duration", str(duration),
                                         "--out", str(self.out), "--quiet", "--name", self.name, *extra],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[tuple[float, str]] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()
        self.stdout = ""

    def _read(self) -> None:
        for line in self.p.stderr:
            self.lines.append((time.time(), line.rstrip("\n")))

    def children(self) -> dict[str, int]:
        """role -> pid of the orchestrator's children (from /proc)."""
        out = {}
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                cmd = (d / "cmdline").read_bytes().split(b"\0")
            except (OSError, IndexError, ValueError):
                continue
            if ppid == self.p.pid and b"teleop.shared.cli" in cmd:
                out[cmd[cmd.index(b"teleop.shared.cli") + 1].decode()] = int(d.name)
        return out

    def wait_running(self, after_s: float = 2.0) -> dict[str, int]:
        """Until the slave's first checkpoint (the loop runs), then after_s more; the children."""
        deadline = time.time() + 60
        while not (self.out / "parts" / "slave.json").exists():
            assert self.p.poll() is None and time.time() < deadline, self.stderr()
            time.sleep(0.05)
        time.sleep(after_s)
        kids = self.children()
        assert set(kids) == {"operator", "slave", "channel", "monitor"}, kids  # the monitor: issue 10
        return kids

    def wait(self, timeout: float = 90) -> int:
        self.stdout = self.p.stdout.read()
        rc = self.p.wait(timeout)
        self._t.join(5)
        return rc

    def stderr(self) -> str:
        return "\n".join(line for _, line in self.lines)

    def first_line(self, text: str, deadline_s: float = 10) -> tuple[float, str]:
        t_end = time.time() + deadline_s
        while time.time() < t_end:
            for t, line in list(self.lines):
                if text in line:
                    return t, line
            time.sleep(0.02)
        raise AssertionError(f"no stderr line with {text!r}:\n{self.stderr()}")

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _assert_gone(kids: dict[str, int], name: str, within_s: float = 2.0, parts: Path | None = None) -> None:
    t_end = time.time() + within_s
    while time.time() < t_end and any(_alive(p) for p in kids.values()):
        time.sleep(0.05)
    left = {r: p for r, p in kids.items() if _alive(p)}
    if left and parts is not None:  # what they are doing: faulthandler dumps every thread to the log
        for p in left.values():
            os.kill(p, signal.SIGUSR1)
        time.sleep(0.5)
        print("\n".join(f"--- {r}.log\n" + (parts / f"{r}.log").read_text()[-6000:] for r in left))
    for p in left.values():  # a failed test leaves no hung process behind
        os.kill(p, signal.SIGKILL)
    assert not left, f"orphans: {left}"
    left = subprocess.run(["pgrep", "-f", "--", f"--name {name}"], capture_output=True, text=True, check=False)
    assert left.returncode in (0, 1), left.stderr  # 1: nothing matched
    assert left.stdout.strip() == "", "orphan processes: " + left.stdout


def _assert_recording_readable(out: Path):
    from teleop.shared.views.rerun_log import read_scalars

    assert (out / "figure.png").read_bytes()[:4] == b"\x89PNG"
    rr = read_scalars(out / "recording.rrd")
    assert "/positions/x_m" in rr and "/positions/x_s" in rr
    return rr


def test_slave_killed_is_reported_within_a_second_and_the_run_is_summarised(tmp_path):
    run = Run(tmp_path, "k9s")
    kids = run.wait_running()
    t_kill = time.time()
    os.kill(kids["slave"], signal.SIGKILL)
    t_line, line = run.first_line("slave died")
    latency = t_line - t_kill
    print(f"crash-report latency {latency * 1e3:.0f} ms: {line}")
    assert latency < 3.0, latency  # POLL_S is 0.1 s; slack for a loaded machine
    assert "exit -9" in line and "SIGKILL" in line and "last log lines" in line
    rc = run.wait()
    assert rc == EXIT_CRASHED, run.stderr()
    _assert_gone(kids, run.name, parts=run.out / "parts")
    s = run.summary()
    assert s["partial"] is True
    assert "slave" in s["partial_parts"]  # its json is the last checkpoint
    ev = [e for e in s["events"] if e["kind"] == "child_exited"]
    assert ev and "slave" in ev[0]["detail"] and ev[0]["role"] == "orchestrator"
    # at most the last second lost: the checkpointed slave covers the run up to ~1 s before the kill
    t_dead = ev[0]["t_s"]
    sl = np.load(run.out / "parts" / "slave.npz")
    assert len(sl["x_s"]) * TS >= t_dead - 1.0 - 0.5, (len(sl["x_s"]), t_dead)
    assert len(np.load(run.out / "parts" / "operator.npz")["x_m"]) * TS >= t_dead - 0.5  # stopped cleanly
    assert s["max_abs_u_s_N"] is not None and s["max_abs_du_s_N"] is not None
    rr = _assert_recording_readable(run.out)
    assert len(rr["/positions/x_s"]) >= len(sl["x_s"]) - 1 / TS  # the slave's rrd up to its last flush
    assert "PARTIAL" in run.stdout


def test_sigterm_to_the_orchestrator_stops_everything_with_a_partial_summary(tmp_path):
    run = Run(tmp_path, "term")
    kids = run.wait_running()
    run.p.send_signal(signal.SIGTERM)
    rc = run.wait()
    assert rc == 128 + signal.SIGTERM, run.stderr()
    _assert_gone(kids, run.name, parts=run.out / "parts")
    s = run.summary()
    assert s["partial"] is True and s["short"], s["short"]
    assert any(e["kind"] == "interrupted" for e in s["events"])
    assert s["max_abs_diff_vs_sim_m"] <= 1e-6  # what ran is still exact
    _assert_recording_readable(run.out)


def test_children_die_with_a_killed_orchestrator(tmp_path):
    run = Run(tmp_path, "o9")
    kids = run.wait_running()
    run.p.kill()
    run.wait()
    _assert_gone(kids, run.name, parts=run.out / "parts")  # PR_SET_PDEATHSIG: SIGTERM, they stop and write
    for role in ("operator", "slave"):
        doc = json.loads((run.out / "parts" / f"{role}.json").read_text())
        assert doc["partial"] is False and doc["steps"] > 20
        assert any(e["kind"] == "signal" and "SIGTERM" in e["detail"] for e in doc["events"])


def test_a_killed_channel_is_restarted_and_rejoins_the_session(tmp_path):
    run = Run(tmp_path, "ch9", 10, "--restart-channel-after", "2")
    kids = run.wait_running(1.5)
    t_kill = time.time()
    os.kill(kids["channel"], signal.SIGKILL)
    t_line, line = run.first_line("channel died")
    assert t_line - t_kill < 3.0 and "link lost" in line
    run.first_line("channel restarted")
    rc = run.wait()
    assert rc == 0, run.stderr()
    _assert_gone(kids, run.name, parts=run.out / "parts")
    s = run.summary()
    kinds = [e["kind"] for e in s["events"]]
    assert "channel_lost" in kinds and "child_restarted" in kinds and "joined_late" in kinds, s["events"]
    assert kinds.index("channel_lost") < kinds.index("child_restarted")
    parts = run.out / "parts"
    c1 = json.loads((parts / "channel.json").read_text())
    c2 = json.loads((parts / "channel-2.json").read_text())
    assert c1["partial"] is True and c2["partial"] is False and c2["joined_late_s"] > 2.0
    assert (parts / "channel-2.json").exists()
    for d in ("ms", "sm"):
        f1, f2 = c1["directions"][d]["forwarded"], c2["directions"][d]["forwarded"]
        assert f1 > 10 and f2 > 10, (f1, f2)  # the second instance forwarded the rest of the run
        assert s[d]["channel"]["forwarded"] == f1 + f2
        assert [i["directions"][d]["forwarded"] for i in s["channel_instances"]] == [f1, f2]
        assert s[d]["lost"] > 0  # what was in flight or sent during the outage
    assert s["steps"] == 200


def test_assemble_writes_what_it_can_when_parts_are_missing(tmp_path):
    """A killed process's npz and the channel's json gone: the summary is still written, says what
    is missing, and keeps the numbers of the side that is there."""
    import shutil
    from dataclasses import replace

    from teleop.shared.commands.summary import assemble
    from teleop.shared.core.scenario import load

    run = Run(tmp_path, "miss", 6)
    run.wait_running(1.0)
    os.kill(run.children()["slave"], signal.SIGKILL)
    assert run.wait() == EXIT_CRASHED
    out = tmp_path / "again"
    shutil.copytree(run.out / "parts", out / "parts")
    (out / "parts" / "slave.npz").unlink()
    (out / "parts" / "channel.json").unlink()
    s = assemble(out, replace(load("paper-1"), duration=6), f"teleop-{run.name}")
    assert s["partial"] is True
    assert "slave.npz" in s["missing"] and "channel.json" in s["missing"]
    assert s["steps"] == 0 and s["max_abs_diff_vs_sim_m"] is None and s["max_abs_u_s_N"] is None
    assert s["max_abs_F_e_felt_N"] is not None  # the operator's trace is there
    assert s["ms"] is not None and "channel" not in s["ms"]  # counts from the receiver alone
    assert json.loads((out / "summary.json").read_text())["missing"] == s["missing"]
    assert (out / "figure.png").exists() and (out / "recording.rrd").exists()


def test_a_channel_started_by_hand_rejoins_an_operator_led_session(tmp_path):
    """No orchestrator: router, slave, operator --lead, channel by hand; the channel is killed and a
    second one started by hand picks up the start the leading operator keeps republishing."""
    from teleop.shared.commands.orchestrate import free_port

    port = free_port()
    name = f"hand{os.getpid()}"
    parts = tmp_path / "parts"
    parts.mkdir()
    common = ["--scenario", "paper-1", "--duration", "8", "--name", name, "--out", str(parts), "--mode", "client",
              "--connect", f"tcp/127.0.0.1:{port}", "--no-rerun"]
    from teleop.shared.core.auth import keygen

    common += ["--sample-key", str(keygen(parts / "sample.key"))]  # sealed; the channel ignores it
    procs: dict[str, subprocess.Popen] = {}

    def start(key: str, argv: list[str]) -> None:
        with open(parts / f"{key}.log", "w") as log:
            procs[key] = subprocess.Popen(CLI + argv, stdout=log, stderr=subprocess.STDOUT)

    try:
        start("router", ["router", "--listen", f"tcp/127.0.0.1:{port}"])
        time.sleep(1.0)
        start("slave", ["slave", *common])
        start("channel", ["channel", *common])
        start("operator", ["operator", *common, "--lead"])
        deadline = time.time() + 60
        while not (parts / "channel.json").exists():
            assert time.time() < deadline and procs["operator"].poll() is None, (parts / "operator.log").read_text()
            time.sleep(0.05)
        time.sleep(1.0)
        procs["channel"].kill()
        time.sleep(1.0)
        start("channel-2", ["channel", *common, "--instance", "2"])
        for key in ("slave", "operator", "channel-2"):
            assert procs[key].wait(60) == 0, (parts / f"{key}.log").read_text()
    finally:
        for p in procs.values():
            stop_process(p, 10)
    c2 = json.loads((parts / "channel-2.json").read_text())
    assert c2["joined_late_s"] > 1.5 and any(e["kind"] == "joined_late" for e in c2["events"])
    for d in ("ms", "sm"):
        assert c2["directions"][d]["forwarded"] > 40, c2["directions"][d]  # about the last 4.5 s of 8
    assert json.loads((parts / "slave.json").read_text())["steps"] == 160


def test_the_status_callback_counts_what_it_cannot_read():
    """Status is unsealed: whatever arrives there is counted, never raised into Zenoh."""
    import types

    import msgpack
    from teleop.shared.commands.orchestrate import Status

    st = Status()
    payloads = [b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"role": [1]}),  # role unhashable
                msgpack.packb({"role": "operator", "x_m": 0.1}),  # x_m without its step n
                msgpack.packb({"role": "operator", "state": "running", "n": 3, "x_m": 0.25}),
                msgpack.packb({"role": "slave", "state": "ready"})]
    for b in payloads:
        st.on_sample(types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda b=b: b)))
    assert st.unreadable == 4
    assert st.x_m == {3: 0.25} and st.ready(["operator", "slave"])


def test_an_orchestrator_failure_is_one_line_and_an_exit_code(tmp_path, monkeypatch, capsys):
    from teleop.shared.cli import main
    from teleop.shared.commands import orchestrate

    def fail(self):
        raise RuntimeError("the router went away\nwhile publishing")

    monkeypatch.setattr(orchestrate._Run, "main", fail)
    assert main(["run", "--duration", "1", "--out", str(tmp_path / "out"), "--quiet"]) == orchestrate.EXIT_NOT_READY
    err = capsys.readouterr().err
    assert err == "teleop run: RuntimeError: the router went away while publishing\n"
    assert main(["run", "--duration", "1", "--out", "/sys/teleop-no-such-out", "--quiet"]) == 2  # mkdir refused
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("teleop run: cannot use the output folder: [Errno")


def _fds_into(folder: Path) -> list[str]:
    """What this process holds open below folder (from /proc/self/fd)."""
    held = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # the descriptor of the listing itself, closed by now
            continue
        if target.startswith(str(folder)):
            held.append(target)
    return held


def test_teleop_run_holds_no_descriptor_of_its_folder_while_and_after_it_runs(tmp_path, monkeypatch, capsys):
    """The children's logs are theirs: the orchestrator closes its copy once a child is spawned, and
    after the run nothing below --out is open (child logs, the folder's lock, results)."""
    from teleop.shared.cli import main
    from teleop.shared.commands import orchestrate

    out = tmp_path / "out"
    during: list[list[str]] = []
    wait_ready = orchestrate._Run._wait_ready

    def spy(self):
        ok = wait_ready(self)
        during.append(sorted(p for p in _fds_into(out) if p.endswith(".log")))
        return ok

    monkeypatch.setattr(orchestrate._Run, "_wait_ready", spy)
    assert main(["run", "--scenario", "paper-1", "--duration", "1", "--out", str(out), "--quiet",
                 "--name", f"fds{os.getpid()}"]) == 0
    assert during == [[]]
    assert sorted(p.name for p in (out / "parts").glob("*.log")) == ["channel.log", "monitor.log", "operator.log",
                                                                    "slave.log"]
    assert _fds_into(out) == []
    capsys.readouterr()
