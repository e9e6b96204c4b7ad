"""Per-run folders, results over Zenoh, `--repeat` services and the journal lines (issue 13)."""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
from teleop.shared.core.auth import keygen
from teleop.shared.runtime.repeat import child_argv
from teleop.shared.runtime.results import (
    RUN_ID_RE,
    ResultsServer,
    choose_run,
    latest_run,
    open_run_folder,
    run_id,
)

CLI = [sys.executable, "-m", "teleop.shared.cli"]


def test_run_id_is_the_same_for_the_same_start_and_differs_between_runs() -> None:
    a = run_id(1_765_650_000.25, b"\x01" * 16)
    assert a == run_id(1_765_650_000.25, b"\x01" * 16)
    utc = datetime.datetime.fromtimestamp(1_765_650_000.25, datetime.UTC)
    assert RUN_ID_RE.match(a) and a.startswith(utc.strftime("%Y%m%d-%H%M%S-")) and a.startswith("20251213-182000-")
    assert run_id(1_765_650_000.25, b"\x02" * 16) != a  # another nonce: another run
    assert run_id(1_765_650_000.25, b"") != run_id(1_765_650_000.30, b"")  # unsealed runs: by epoch


def test_run_folders_never_overwrite_and_latest_follows(tmp_path: Path) -> None:
    f1, s1 = open_run_folder(tmp_path, "20261213-100000-aaaaaaaa", "channel")
    f2, s2 = open_run_folder(tmp_path, "20261213-100000-aaaaaaaa", "channel")  # a restarted channel, same run
    assert (f1, s1) == (tmp_path / "20261213-100000-aaaaaaaa", "channel") and (f2, s2) == (f1, "channel-2")
    assert latest_run(tmp_path) == "20261213-100000-aaaaaaaa"
    open_run_folder(tmp_path, "20261213-100500-bbbbbbbb", "slave")
    assert latest_run(tmp_path) == "20261213-100500-bbbbbbbb"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["20261213-100000-aaaaaaaa", "20261213-100500-bbbbbbbb",
                                                          "latest"]


def test_choose_run_prefers_the_newest_run_both_ends_hold() -> None:
    assert choose_run({"operator": ["20261213-100000-aaaaaaaa", "20261213-110000-cccccccc"],
                       "slave": ["20261213-100000-aaaaaaaa", "20261213-105000-bbbbbbbb"],
                       "channel": ["20261213-120000-dddddddd"]}) == "20261213-100000-aaaaaaaa"
    assert choose_run({"slave": ["20261213-105000-bbbbbbbb"], "channel": ["20261213-120000-dddddddd"]}) == \
        "20261213-105000-bbbbbbbb"
    assert choose_run({"channel": []}) is None


def test_the_server_answers_exactly_what_the_selector_names(tmp_path: Path) -> None:
    for rid in ("20261213-100000-aaaaaaaa", "20261213-110000-bbbbbbbb"):
        (tmp_path / rid).mkdir()
        (tmp_path / rid / "slave.json").write_text(json.dumps({"run_id": rid}))
        (tmp_path / rid / "slave.npz").write_bytes(b"NPZ" + rid.encode())
        (tmp_path / rid / "operator.json").write_text("{}")  # another role's file: not served by the slave
    srv = ResultsServer("teleop/lab1", "slave", roots=[tmp_path])
    got: list[tuple[str, dict]] = []

    def reply(key: str, payload: bytes) -> None:
        got.append((key, msgpack.unpackb(payload, raw=False)))

    assert srv.answer("teleop/lab1/results/*/index", reply) == 1
    assert got[0] == ("teleop/lab1/results/slave/index",
                      {"role": "slave", "runs": ["20261213-100000-aaaaaaaa", "20261213-110000-bbbbbbbb"]})
    got.clear()
    assert srv.answer("teleop/lab1/results/*/20261213-110000-bbbbbbbb/*", reply) == 1
    key, doc = got[0]
    assert key == "teleop/lab1/results/slave/20261213-110000-bbbbbbbb/slave"
    assert json.loads(doc["json"]) == {"run_id": "20261213-110000-bbbbbbbb"}
    assert doc["npz"] == b"NPZ20261213-110000-bbbbbbbb"
    got.clear()
    assert srv.answer("teleop/lab1/results/operator/**", reply) == 0  # not this role
    assert srv.answer("teleop/other/results/**", reply) == 0  # not this session
    assert srv.answer("teleop/lab1/results/slave/**", reply) == 3  # index + two runs
    assert srv.errors == 0


def test_repeat_children_drop_repeat_and_wait_for_their_start_without_limit() -> None:
    argv = child_argv("slave", ["slave", "--name", "lab1", "--repeat", "--runs-dir", "/r"])
    assert argv[1:] == ["-m", "teleop.shared.cli", "slave", "--name", "lab1", "--runs-dir", "/r", "--wait-start", "inf"]


def test_repeat_without_runs_dir_is_refused_with_what_to_change() -> None:
    r = subprocess.run(CLI + ["slave", "--repeat", "--insecure"], capture_output=True, text=True, check=False, timeout=60)
    assert r.returncode == 2 and "--repeat needs --runs-dir DIR" in r.stderr


def test_out_and_runs_dir_together_are_refused(tmp_path: Path) -> None:
    r = subprocess.run(CLI + ["slave", "--insecure", "--out", str(tmp_path / "a"), "--runs-dir", str(tmp_path / "b"),
                              "--mode", "peer", "--wait-start", "1"], capture_output=True, text=True, check=False, timeout=60)
    assert r.returncode == 2 and "not both" in r.stderr, r.stderr


def test_a_start_under_way_or_of_a_skipped_run_is_refused() -> None:
    """The slave never joins a run that began more than UNDER_WAY_S ago, nor one --skip-run names;
    a start just published (0.5 s ahead) is taken."""
    from teleop.shared.cli import build_parser
    from teleop.shared.runtime.node import UNDER_WAY_S, Node

    ep_skip = time.time() + 0.5
    skipped = run_id(ep_skip, b"")
    args = build_parser().parse_args(["slave", "--insecure", "--mode", "peer", "--name", f"uw{os.getpid()}",
                                      "--skip-run", "x", "--skip-run", skipped])
    node = Node("slave", args)
    try:
        def start(epoch: float) -> bytes:
            return msgpack.packb({"cmd": "start", "epoch": epoch, "steps": 80, "leader": "operator", "nonce": b""})

        assert node._ctl(start(time.time() - UNDER_WAY_S - 2.0)) == "under_way"
        node.local_epoch = lambda epoch, leader: epoch - 10.0  # the operator's clock is 10 s ahead
        assert node._ctl(start(time.time() + 5.0)) == "under_way"  # 5 s ahead of ours = 5 s under way
        node.local_epoch = lambda epoch, leader: epoch
        assert node._ctl(start(ep_skip)) == "skipped_run"
        assert node._start is None
        assert node._ctl(start(time.time() + 0.5)) is None
        assert node._start is not None
    finally:
        node.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(path: Path, text: str, proc: subprocess.Popen, timeout: float = 60) -> None:
    end = time.time() + timeout
    while text not in (path.read_text() if path.exists() else ""):
        if proc.poll() is not None or time.time() > end:
            logs = "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(path.parent.glob("*.log")))
            raise AssertionError(f"{path.name}: no {text!r} (exit {proc.poll()})\n{logs}")
        time.sleep(0.1)


def test_services_repeat_sessions_and_summarize_collects_each_run_over_zenoh(tmp_path: Path) -> None:
    """A router, a channel and a slave as `--repeat` services with --runs-dir, and two operator runs
    led by hand: each run gets its own folder on every host, the services serve every run, and
    `teleop summarize --session --connect` rebuilds an exact summary of either run over Zenoh."""
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    name = f"rs{os.getpid()}"
    key = keygen(tmp_path / "sample.key")
    logs: dict[str, Path] = {}
    procs: dict[str, subprocess.Popen] = {}

    def start(label: str, cmd: list[str]) -> subprocess.Popen:
        logs[label] = tmp_path / f"{label}.log"
        with open(logs[label], "w") as f:
            procs[label] = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
        return procs[label]

    common = ["--scenario", "fast", "--duration", "3", "--name", name, "--mode", "client", "--connect", ep]
    try:
        router = start("router", CLI + ["router", "--listen", ep])
        _wait_for(logs["router"], "listening", router)
        start("slave", CLI + ["slave", *common, "--sample-key", str(key), "--repeat", "--runs-dir",
                              str(tmp_path / "robot")])
        start("channel", CLI + ["channel", *common, "--repeat", "--runs-dir", str(tmp_path / "chan")])
        runs = []
        for i in range(2):
            # --wait-start 150: the services' session processes start while this machine may be busy
            op = start(f"operator{i}", CLI + ["operator", *common, "--sample-key", str(key), "--lead", "--runs-dir",
                                              str(tmp_path / "op"), "--serve-results", "60", "--wait-start", "150"])
            _wait_for(logs[f"operator{i}"], "serving the results", op, timeout=200)
            text = logs[f"operator{i}"].read_text()
            rid = text.split("teleop operator: run ", 1)[1].split()[0]
            assert RUN_ID_RE.match(rid) and f"run {rid} ended: 60 of 60 steps" in text, text
            runs.append(rid)
            if i == 0:
                op.send_signal(signal.SIGTERM)  # ends the wait at once
                assert op.wait(10) == 0
        assert runs[0] != runs[1]
        for host in ("op", "robot", "chan"):  # a folder per run on every host, none overwritten
            folders = sorted(p.name for p in (tmp_path / host).iterdir() if p.name != "latest")
            assert folders == sorted(runs), (host, folders)
            assert latest_run(tmp_path / host) == runs[1]
        assert not list((tmp_path / "chan").glob("*/channel-2.json"))  # no child took a finished run's start
        for rid, out in ((None, tmp_path / "sum-latest"), (runs[0], tmp_path / "sum-first")):
            cmd = CLI + ["summarize", "--session", name, "--mode", "client", "--connect", ep, "--out", str(out)]
            r = subprocess.run(cmd + (["--run", rid] if rid else []), capture_output=True, text=True, check=False, timeout=120)
            assert r.returncode == 0, r.stdout + r.stderr
            s = json.loads((out / "summary.json").read_text())
            assert s["run_id"] == (rid or runs[1]) and s["recording_id"] == s["run_id"]
            assert s["steps"] == 60 and s["max_abs_diff_vs_sim_m"] == 0.0 and s["scenario"] == "fast"
            assert s["ms"]["late"] == 0 and s["sm"]["lost"] == 0 and "summarize" in s["cpu_s"]
            assert sorted(p.name for p in (out / "parts").glob("*.json")) == ["channel.json", "operator.json",
                                                                                "slave.json"]
        bad = subprocess.run(CLI + ["summarize", "--session", "nobody", "--mode", "client", "--connect", ep,
                                    "--out", str(tmp_path / "none"), "--timeout", "2"],
                             capture_output=True, text=True, check=False, timeout=60)
        assert bad.returncode == 4 and "no process answered" in bad.stderr
        for role in ("slave", "channel"):  # SIGTERM ends a service cleanly, whatever it was doing
            procs[role].send_signal(signal.SIGTERM)
        for role in ("slave", "channel"):
            assert procs[role].wait(20) == 0
            text = logs[role].read_text()
            assert "stopped after 2 session(s)" in text, text
            assert text.count(" ended: ") == 2, text
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.mark.parametrize("spelling", ["--connect", "--rerun-connect"])
def test_run_names_the_rerun_url_rerun_connect_and_warns_on_the_old_spelling(spelling: str, tmp_path: Path) -> None:
    from teleop.shared.cli import build_parser

    r = subprocess.run(CLI + ["run", spelling, "http://nowhere", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, check=False, timeout=60)
    assert r.returncode == 2 and "--rerun-connect 'http://nowhere': a Rerun gRPC URL" in r.stderr
    assert ("old name of --rerun-connect" in r.stderr) == (spelling == "--connect")
    assert build_parser().parse_args(["run", spelling, "rerun+http://h:9876/proxy"]).rerun_url == \
        "rerun+http://h:9876/proxy"


def test_a_repeat_service_killed_with_9_leaves_no_session_process(tmp_path: Path) -> None:
    """The session child is tied to the service's life (PR_SET_PDEATHSIG): kill -9 of a --repeat
    slave must not leave its child waiting for a start forever (seen before the fix: orphans with
    --wait-start inf after a test killed its services)."""
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    log = tmp_path / "slave.log"
    with open(log, "w") as f:
        svc = subprocess.Popen(CLI + ["slave", "--scenario", "fast", "--name", f"k9{os.getpid()}", "--insecure",
                                      "--mode", "client", "--connect", ep, "--repeat", "--runs-dir",
                                      str(tmp_path / "runs")], stdout=f, stderr=subprocess.STDOUT)
    child = None
    try:
        end = time.time() + 60
        while child is None and time.time() < end:  # the session process: the one whose parent is svc
            out = subprocess.run(["pgrep", "-P", str(svc.pid)], capture_output=True, text=True, check=False).stdout
            child = int(out.split()[0]) if out.split() else None
            time.sleep(0.2)
        assert child is not None, log.read_text()
        svc.kill()
        svc.wait(10)
        end = time.time() + 20
        while time.time() < end and os.path.exists(f"/proc/{child}") and \
                Path(f"/proc/{child}/stat").read_text().split()[2] != "Z":
            time.sleep(0.1)
        gone = not os.path.exists(f"/proc/{child}") or Path(f"/proc/{child}/stat").read_text().split()[2] == "Z"
        assert gone, f"session process {child} still runs after its service was killed\n{log.read_text()}"
    finally:
        if svc.poll() is None:
            svc.kill()
            svc.wait()
        if child is not None:  # on a failure: not left behind by the test either
            with contextlib.suppress(ProcessLookupError):
                os.kill(child, signal.SIGKILL)
