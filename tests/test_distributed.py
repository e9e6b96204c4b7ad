"""Real OS processes, real Zenoh on loopback: `teleop run` against `teleop sim`."""

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from teleop.shared.commands.orchestrate import free_port
from teleop.shared.core.protocol import SlaveSample, encode

TIMEOUT = 150
TS = 0.05  # the "fast" scenario's period: a sample not late arrived within h + Ts of its creation


def run(tmp: Path, *extra: str, channel: str | None = None, port: int | None = None,
        name: str = "t") -> dict:
    out = tmp / "out"
    cmd = [sys.executable, "-m", "teleop.shared.cli", "run", "--scenario", "fast", "--out", str(out),
           "--quiet", "--name", name, *extra]
    if port:
        cmd += ["--port", str(port)]
    if channel:
        cfg = tmp / "channel.toml"
        cfg.write_text(channel)
        cmd += ["--channel-config", str(cfg)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((out / "summary.json").read_text())
    s["_out"] = out
    s["_stdout"] = r.stdout
    return s


def _counts_identity(s):
    for d in ("ms", "sm"):
        x = s[d]
        assert x["consumed"] == x["released"] + x["late"] + x["lost"], (d, x)
        assert x["identity_ok"]


def _inject_garbage(port: int, name: str, stop: threading.Event, sent: list) -> None:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    deadline = time.time() + 30
    while time.time() < deadline and not stop.is_set():
        try:
            with zenoh.open(cfg) as s:
                running = threading.Event()  # well inside the run: the slave says it runs (a loaded
                # machine took more than the 4 s this used to sleep to start the processes)
                sub = s.declare_subscriber(f"teleop/{name}/status/slave",
                                           lambda m, ev=running: b"running" in m.payload.to_bytes() and ev.set())
                running.wait(60)
                time.sleep(1.0)
                sub.undeclare()
                key = f"teleop/{name}/ms/rx"
                bad = [b"\xc1garbage", b"", b"\x93\x01\x02\x03",
                       encode(SlaveSample(seq=1, k=30, t_send=time.time(), x_s=9.0, v_s=0.0, F_e=0.0, u_s=0.0))]
                for payload in bad:
                    s.put(key, payload)
                    sent.append(payload)
                for payload in bad[:3]:  # malformed at the channel's input: counted there, not relayed
                    s.put(f"teleop/{name}/ms/tx", payload)
                return
        except zenoh.ZError:
            time.sleep(0.2)


def test_constant_delay_reproduces_sim_exactly_and_survives_garbage(tmp_path):
    port = free_port()
    stop = threading.Event()
    sent: list = []
    th = threading.Thread(target=_inject_garbage, args=(port, "g", stop, sent), daemon=True)
    th.start()
    s = run(tmp_path, port=port, name="g")
    stop.set()
    th.join(5)
    _counts_identity(s)
    for d in ("ms", "sm"):
        assert s[d]["consumed"] > 100
        assert s[d]["released"] == s[d]["consumed"] and s[d]["late"] == 0 and s[d]["lost"] == 0
        # slack = tick - arrival: created during tick k-1, held exactly h, consumed at tick k+d, so
        # every sample waits less than one period, plus the receiving tick's own wake-up error
        woke_late = s["loops"]["slave" if d == "ms" else "operator"]["period_error_ms"]["max"] * 1e-3
        assert 0 < s[d]["slack_s"]["min"] and s[d]["slack_s"]["max"] <= TS + woke_late + 5e-3, s[d]["slack_s"]
        # reconstructed = emulated + transport, +/- the clock-offset estimate's error (sub-ms)
        assert 0.25 - 1e-3 <= s[d]["delay_s"]["min"] and s[d]["delay_s"]["max"] < 0.25 + TS
    assert s["max_abs_diff_vs_sim_m"] <= 1e-6
    assert len(sent) == 4
    assert s["ms"]["rejected"] == 4, s["ms"]
    assert s["ms"]["rejected_reasons"]  # decoder rejects by reason (the slave sample is a wrong type)
    assert s["ms"]["channel"]["rejected"] == 3
    for role in ("operator", "slave"):
        assert s["loops"][role]["ticks"] == s["steps"]
    assert "max |x_s - x_s(teleop sim)|" in s["_stdout"]


def test_without_the_channel_operator_and_slave_talk_directly(tmp_path):
    s = run(tmp_path, "--no-channel")
    _counts_identity(s)
    for d in ("ms", "sm"):
        assert "channel" not in s[d]
        assert s[d]["late"] == 0 and s[d]["lost"] == 0
        # only the real (loopback) network's delay; its tail is the receiving loop's own scheduling
        # (a callback waits for the GIL behind the tick's work; 78 ms seen on a loaded 2-core machine)
        assert s[d]["delay_s"]["median"] < 0.01 and s[d]["delay_s"]["max"] < 0.25
    assert s["max_abs_diff_vs_sim_m"] <= 1e-6  # the playout still makes it exactly h


def test_jitter_below_h_reproduces_sim_exactly(tmp_path):
    ch = ('[ms]\ndelay_s = 0.2\njitter = {kind = "uniform", half_width_s = 0.05}\n'
          '[sm]\ndelay_s = 0.2\njitter = {kind = "uniform", half_width_s = 0.05}\n')
    s = run(tmp_path, "--playout-h", "0.3", channel=ch)
    _counts_identity(s)
    for d in ("ms", "sm"):
        assert s[d]["late"] == 0 and s[d]["lost"] == 0
        dl = s[d]["delay_s"]
        assert dl["min"] >= 0.15 and dl["max"] < 0.3 + TS and dl["max"] - dl["min"] > 0.05  # jitter was there
        # uniform +-50 ms jitter on samples 50 ms apart: a neighbour overtakes when the difference of two
        # draws (triangular on +-100 ms) is below -50 ms, probability 1/8, so ~20 of the ~160 samples
        # (sd ~4); two samples apart need < -100 ms: never
        assert 5 <= s[d]["channel"]["reordered"] <= 40, s[d]["channel"]
    assert s["max_abs_diff_vs_sim_m"] <= 1e-6


def test_loss_and_duplication_counts_match_the_channel(tmp_path):
    ch = ('[ms]\ndelay_s = 0.25\nloss = {kind = "bernoulli", p = 0.1}\nduplicate = {p = 0.1}\n'
          '[sm]\ndelay_s = 0.25\nloss = {kind = "gilbert_elliott", p_gb = 0.05, p_bg = 0.3}\n'
          'duplicate = {p = 0.1}\n')
    s = run(tmp_path, channel=ch)
    _counts_identity(s)
    for d in ("ms", "sm"):
        x = s[d]
        last_k = x["consumed"]  # consumed k = 1 .. consumed
        dropped = [k for k in x["channel"]["dropped_k"] if 1 <= k <= last_k]
        dups = [k for k in x["channel"]["duplicated_k"] if 1 <= k <= last_k]
        assert len(dropped) > 3 and len(dups) > 3
        # missing at their tick: the channel's drops, plus (rarely, on a loaded machine) a sample a
        # stalled sender created too late or one still in flight when the receiver stopped
        assert len(dropped) <= x["lost"] + x["late"] <= len(dropped) + 2, (d, x["lost"], x["late"], dropped)
        assert x["late"] <= 0.02 * x["consumed"]  # timing only: the channel's own delay is exactly h
        assert len(dups) <= x["duplicates"] <= len(x["channel"]["duplicated_k"])
    # every missing sample is concealed, or (more than max_conceal in a row) held through
    assert 0 < s["concealed"]["master_at_slave"] <= s["ms"]["lost"]
    assert 0 < s["concealed"]["slave_at_operator"] <= s["sm"]["lost"]
    # the distributed run is the offline run with the channel's own seeded impairments, step for step
    # (when scheduling added no missing sample of its own: then exactly the channel's drops are missing)
    assert s["max_abs_diff_vs_sim_same_faults_m"] is not None
    only_channel = all(s[d]["late"] == 0 and s[d]["lost"] == len(
        [k for k in s[d]["channel"]["dropped_k"] if 1 <= k <= s[d]["consumed"]]) for d in ("ms", "sm"))
    if only_channel:
        assert s["max_abs_diff_vs_sim_same_faults_m"] <= 1e-9, s["max_abs_diff_vs_sim_same_faults_m"]
    # concealment (and hold) keep the loop stable and close to the lossless run, the forces bounded
    assert s["max_error_m"] < 0.15 and s["rms_error_m"] < 0.35 * s["rms_lag_m"]
    assert s["max_abs_u_s_N"] < 10.0


def test_h_below_some_delays_late_samples_are_concealed(tmp_path):
    ch = ('[ms]\ndelay_s = 0.2\njitter = {kind = "uniform", half_width_s = 0.15}\n'
          '[sm]\ndelay_s = 0.25\n')
    s = run(tmp_path, channel=ch)
    _counts_identity(s)
    ms = s["ms"]
    # the last consumed sample, when late, may arrive after the slave stopped: then it is lost
    assert ms["late"] > 5 and ms["lost"] <= 1
    assert s["concealed"]["master_at_slave"] <= ms["late"] + ms["lost"]  # the rest held through
    # late = not there at tick k + d, i.e. delay > h + Ts (minus the sender's creation time within
    # its tick): roughly the share of emulated delays above 0.3 s, (0.35 - 0.3) / 0.3 = 17 %
    assert 0.03 < ms["late"] / ms["consumed"] < 0.3
    assert s["sm"]["late"] <= 0.02 * s["sm"]["consumed"]  # exactly h: late only through scheduling on a loaded machine
    assert np.isfinite(s["max_error_m"]) and s["max_error_m"] < 0.1
    assert s["max_abs_diff_vs_sim_m"] > 0  # late samples are the only source of difference


def test_recording_holds_all_three_processes_in_one_recording(tmp_path):
    from teleop.shared.core.scenario import load
    from teleop.shared.core.sim import simulate
    from teleop.shared.views.rerun_log import read_scalars

    s = run(tmp_path)
    rr = read_scalars(s["_out"] / "recording.rrd")
    assert rr.recording_ids == {s["recording_id"]}
    assert rr.application_ids == {"teleop-dgpc"}
    for path in ("/positions/x_m", "/forces/F_h",                # operator
                 "/positions/x_s", "/control/u_s", "/network/ms/delay",   # slave
                 "/network/ms/channel_dropped", "/timing/channel/period_error_ms",  # channel
                 "/tracking/error"):
        assert path in rr, path
    # the recording holds exactly what the processes computed ...
    parts = s["_out"] / "parts"
    np.testing.assert_array_equal(rr["/positions/x_s"], np.load(parts / "slave.npz")["x_s"])
    np.testing.assert_array_equal(rr["/positions/x_m"], np.load(parts / "operator.npz")["x_m"])
    # ... which is teleop sim, when scheduling made no sample late (a loaded machine can)
    if all(s[d]["late"] == 0 and s[d]["lost"] == 0 for d in ("ms", "sm")):
        sim = simulate(load("fast"))
        np.testing.assert_allclose(rr["/positions/x_s"], sim.traces["x_s"], atol=1e-9)
        np.testing.assert_allclose(rr["/positions/x_m"], sim.traces["x_m"], atol=1e-9)
    png = (s["_out"] / "figure.png").read_bytes()
    assert png[:4] == b"\x89PNG"


def test_slave_refuses_an_unstable_tuning(tmp_path):
    toml = tmp_path / "bad.toml"
    toml.write_text('base = "paper-1"\n[dgpc]\nscaling = "si"\nR = 1.0\n')
    r = subprocess.run([sys.executable, "-m", "teleop.shared.cli", "slave", "--scenario", str(toml)],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2
    assert "refusing to start" in r.stderr and "unstable" in r.stderr


@pytest.mark.parametrize("body,msg", [("[xx]\n", "unknown table"), ("[ms]\ndelai_s = 1\n", "delai_s")])
def test_channel_refuses_a_bad_config(tmp_path, body, msg):
    from teleop.shared.core.impairments import load_channel_config as load_config

    p = tmp_path / "c.toml"
    p.write_text(body)
    with pytest.raises(ValueError, match=msg):
        load_config(p, 0.25, 0.25)


def test_ctrl_c_stops_cleanly_without_orphans(tmp_path):
    import os
    import signal

    out = tmp_path / "out"
    name = f"cc{os.getpid()}"
    p = subprocess.Popen([sys.executable, "-m", "teleop.shared.cli", "run", "--scenario", "fast", "--duration",
                          "60", "--out", str(out), "--quiet", "--name", name],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not (out / "parts" / "operator.json").exists():
        time.sleep(0.2)
    time.sleep(4.0)  # running
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stdout + stderr
    s = json.loads((out / "summary.json").read_text())
    assert 20 < s["steps"] < 1200  # a partial run, summarised
    assert s["max_abs_diff_vs_sim_m"] <= 1e-6
    left = subprocess.run(["pgrep", "-f", "--", f"--name {name}"], capture_output=True, text=True, check=False)
    assert left.stdout.strip() == "", "orphan processes: " + left.stdout


def test_the_operators_own_playout_delay_reaches_the_slaves_concealment(tmp_path):
    """By hand the operator may play out at its own --playout-h (0.35 s; the scenario's delay_sm is
    0.25 s). The slave learns it from the start message and conceals a lost master sample with F_e as
    felt at the master at that delay: the run is the offline run with the channel's own seeded drops,
    step for step. (With the scenario's delay the concealed felt force, hence x_s, was off.)"""
    from launch import run_roles

    cfg = tmp_path / "channel.toml"
    cfg.write_text('[ms]\ndelay_s = 0.25\nloss = {kind = "bernoulli", p = 0.15}\n[sm]\ndelay_s = 0.25\n')
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    s = run_roles(tmp_path, router_listen=ep, connect=ep, name="oph",
                  extra={"operator": ["--playout-h", "0.35"], "channel": ["--channel-config", str(cfg), "--seed", "3"]})
    assert s["_operator"]["d"] == 7 and s["_slave"]["d_sm"] == 7 and s["_slave"]["d"] == 5
    dropped = [k for k in s["ms"]["channel"]["dropped_k"] if 1 <= k <= s["ms"]["consumed"]]
    assert len(dropped) >= 3 and s["concealed"]["master_at_slave"] > 0
    if s["ms"]["late"] == 0 and s["ms"]["lost"] == len(dropped) and s["sm"]["late"] == s["sm"]["lost"] == 0:
        assert s["max_abs_diff_vs_sim_same_faults_m"] <= 1e-9, s["max_abs_diff_vs_sim_same_faults_m"]
    else:  # a loaded machine added a missing sample of its own: then only close
        assert s["max_abs_diff_vs_sim_same_faults_m"] < 0.02
