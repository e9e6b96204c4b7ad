"""Across hosts: router + operator + channel + slave started by hand (the operator leads), in
network namespaces the test creates, with a shifted operator clock, and with mutual TLS + ACL."""

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from launch import run_roles
from teleop.shared.commands.orchestrate import free_port
from teleop.shared.core.protocol import MasterSample, encode

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
SHIFT = 2.5
H = 0.25  # scenario `fast`


def _harness():
    spec = importlib.util.spec_from_file_location("netns_harness", DEPLOY / "netns" / "harness.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def faketime() -> list[str]:
    """Debian's faketime, installed here if missing (we are root in CI); only CLOCK_REALTIME is
    shifted: libfaketime's monotonic faking breaks Python's timed waits. Its "monotonic fix" is off:
    it breaks the GIL's timed wait (deploy/README.md section 6, test_clockstep)."""
    if shutil.which("faketime") is None and os.geteuid() == 0 and shutil.which("apt-get"):
        subprocess.run(["apt-get", "install", "-y", "-q", "faketime"], capture_output=True, check=False)
        if shutil.which("faketime") is None:
            subprocess.run(["apt-get", "update", "-q"], capture_output=True, check=False)
            subprocess.run(["apt-get", "install", "-y", "-q", "faketime"], capture_output=True, check=False)
    if shutil.which("faketime") is None:
        pytest.skip("faketime is not installed (apt-get install faketime)")
    return ["env", "FAKETIME_DONT_FAKE_MONOTONIC=1", "FAKETIME_FORCE_MONOTONIC_FIX=0", "faketime", "-f", f"+{SHIFT}s"]


@pytest.fixture
def topo():
    h = _harness()
    reason = h.unavailable_reason()
    if reason:
        pytest.skip(reason)
    with h.Topology(prefix=f"m{os.getpid() % 10000}") as t:
        yield t


def _in(topo, host: str) -> list[str]:
    return ["ip", "netns", "exec", topo.ns(host)]


def _hosts(topo) -> dict[str, list[str]]:
    return {"router": _in(topo, "router"), "operator": _in(topo, "op"), "channel": _in(topo, "chan"),
            "slave": _in(topo, "slave")}


def _check_reproduces(s: dict) -> None:
    for d in ("ms", "sm"):
        x = s[d]
        assert x["consumed"] > 100 and x["released"] == x["consumed"], (d, x)
        assert x["late"] == 0 and x["lost"] == 0
    assert s["max_abs_diff_vs_sim_m"] <= 1e-6


def test_three_hosts_in_namespaces_reproduce_sim(tmp_path, topo):
    ep = f"tcp/{topo.ip('router')}:7447"
    s = run_roles(tmp_path, router_listen=ep, connect=ep, name="ns3", prefix=_hosts(topo))
    _check_reproduces(s)
    rtt = s["clock"]["slave_to_operator"]["rtt_min"]
    print(f"\nnetns: slave<->operator clock rtt_min {rtt * 1e3:.3f} ms, offset "
          f"{s['clock']['slave_to_operator']['offset'] * 1e3:+.3f} ms")
    assert abs(s["clock"]["slave_to_operator"]["offset"]) < 1e-3
    assert 0 < rtt < 0.01


def test_operator_clock_shifted_offset_delays_and_reproduction(tmp_path, faketime):
    h = _harness()
    use_ns = h.unavailable_reason() is None
    ctx = h.Topology(prefix=f"f{os.getpid() % 10000}") if use_ns else None
    try:
        if ctx is not None:
            ctx.up()
            ep = f"tcp/{ctx.ip('router')}:7447"
            prefix = _hosts(ctx)
        else:
            port = free_port()
            ep = f"tcp/127.0.0.1:{port}"
            prefix = {}
        prefix["operator"] = prefix.get("operator", []) + faketime
        # libfaketime intercepts every clock read of every thread of the instrumented operator, which
        # stalls up to ~30 ms at times (measured in CI on an idle machine: period error max 29.5 ms, one
        # sample 0.7 ms late at h = the channel's 250 ms); h = 300 ms gives every sample 100 ms of
        # slack: this test is about clock offsets, not about a one-period margin
        s = run_roles(tmp_path, router_listen=ep, connect=ep, name="ft", prefix=prefix,
                      extra={"operator": ["--no-rerun", "--playout-h", "0.3"], "slave": ["--playout-h", "0.3"]})
    finally:
        if ctx is not None:
            ctx.down()
    _check_reproduces(s)
    est = s["clock"]["slave_to_operator"]      # operator - slave
    back = s["clock"]["operator_to_slave"]     # slave - operator
    print(f"\nfaketime +{SHIFT}s on the operator ({'namespaces' if use_ns else 'loopback'}): slave estimates "
          f"{est['offset']:.6f} s (bound {est['bound'] * 1e3:.3f} ms, rtt_min {est['rtt_min'] * 1e3:.3f} ms); "
          f"operator estimates {back['offset']:.6f} s (bound {back['bound'] * 1e3:.3f} ms, rtt_min {back['rtt_min'] * 1e3:.3f} ms, n {back['n_exchanges']})")
    assert abs(est["offset"] - SHIFT) < 1e-3
    # the operator's own estimate (its process is the instrumented one) stays within its own bound,
    # and its playout uses the tighter of the two estimates
    assert abs(back["offset"] + SHIFT) <= back["bound"]
    assert abs(s["_operator"]["clock_used"]["offset_operator_minus_slave"] - SHIFT) < 1e-3
    # reconstructed one-way delays against the delays the channel actually applied, sample by sample:
    # what is left is the channel -> receiver transport and the two offset estimates' errors
    import numpy as np

    parts = s["_parts"]
    ch = json.loads((parts / "channel.json").read_text())["directions"]
    for d, rx_role, col, tr in (("ms", "slave", "ms_delay", est), ("sm", "operator", "sm_delay", back)):
        rec = np.load(parts / f"{rx_role}.npz")[col]
        dd = round(s[f"h_{d}_s"] / 0.05)
        applied = ch[d]["applied_delay_by_k"]
        diffs = np.array([rec[n] - applied[str(n - dd)] for n in range(dd + 1, len(rec))
                          if str(n - dd) in applied and np.isfinite(rec[n])])
        # the channel -> receiver hop (through the router) is real transport: at least about half the
        # best clock round trip between the same processes, measured independently in this run
        hop = tr["rtt_min"] / 2
        q5, q50, q95 = np.percentile(diffs - hop, [5, 50, 95])
        print(f"  {d}: {len(diffs)} samples, reconstructed - applied - hop ({hop * 1e3:.3f} ms): median "
              f"{q50 * 1e3:+.3f} ms, p5 {q5 * 1e3:+.3f} ms, p95 {q95 * 1e3:+.3f} ms")
        assert len(diffs) > 100
        assert abs(q50) < 1e-3 and q5 > -1e-3, (d, q5, q50)
        assert (diffs - hop).min() > -5e-3  # single outliers: a stamp taken late on a busy core
        # transport bursts on a loaded 2-core machine (3.5 ms seen idle, 10.7 ms with a second test suite
        # running), not clock error: the clock is checked by the median above
        assert q95 < 25e-3


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", str(DEPLOY / "certs" / "make-certs.sh"), str(d)], check=True, capture_output=True)
    return d


def _tls(certs: Path, role: str) -> list[str]:
    return ["--zenoh-config", str(DEPLOY / "zenoh" / "mtls" / f"{role}.json5"), "--tls-ca", str(certs / "ca.pem"),
            "--tls-cert", str(certs / f"{role}.pem"), "--tls-key", str(certs / f"{role}-key.pem")]


def _rogue(certs: Path, ep: str, role: str, name: str, stop: threading.Event, tally: dict) -> None:
    cfg = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "mtls" / f"{role}.json5"))
    tls = "transport/link/tls/"
    for k, v in (("connect/endpoints", [ep]), (tls + "root_ca_certificate", str(certs / "ca.pem")),
                 (tls + "connect_certificate", str(certs / f"{role}.pem")),
                 (tls + "connect_private_key", str(certs / f"{role}-key.pem"))):
        cfg.insert_json5(k, json.dumps(v))
    with zenoh.open(cfg) as s:
        k = 1
        while not stop.wait(0.02):
            for key in (f"teleop/{name}/ms/tx", f"teleop/{name}/ms/rx"):
                forged = MasterSample(seq=10_000 + k, k=k, t_send=time.time(), x_m=0.5, v_m=0.0, F_h=5.0,
                                      F_e_felt=0.0)
                s.put(key, encode(forged))
                tally[role] = tally.get(role, 0) + 1
            k += 1


def test_mtls_acl_rogue_certificates_get_nothing_to_the_slave(tmp_path, certs):
    """viewer and slave certificates are stopped by the router's access control; a channel
    certificate may put on */rx, so its forgeries reach the slave, which refuses them because they
    carry no valid tag of the operator's and slave's sample key."""
    from teleop.shared.core.auth import keygen

    key = keygen(tmp_path / "sample.key")
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    name = "sec"
    nocert: list = []
    stop = threading.Event()
    tally: dict = {}
    rogues = [threading.Thread(target=_rogue, args=(certs, ep, role, name, stop, tally), daemon=True)
              for role in ("viewer", "slave", "channel")]
    router_extra = ["--zenoh-config", str(DEPLOY / "zenoh" / "mtls" / "router.json5"), "--tls-ca",
                    str(certs / "ca.pem"), "--tls-cert", str(certs / "router.pem"), "--tls-key",
                    str(certs / "router-key.pem")]

    def start_rogues():
        time.sleep(3.0)  # the router is up and the run is starting
        for t in rogues:
            t.start()
        # no certificate at all: a one-line reason, not a timeout
        nocert.append(subprocess.run([sys.executable, "-m", "teleop.shared.cli", "operator", "--scenario", "fast",
                                      "--name", name, "--insecure", "--mode", "client", "--connect", ep, "--tls-ca",
                                      str(certs / "ca.pem")], capture_output=True, text=True, timeout=60,
                                     check=False))

    threading.Thread(target=start_rogues, daemon=True).start()
    try:
        s = run_roles(tmp_path, router_listen=ep, connect=ep, name=name,
                      extra={"router": router_extra,
                             "operator": _tls(certs, "operator") + ["--sample-key", str(key)],
                             "channel": _tls(certs, "channel"),
                             "slave": _tls(certs, "slave") + ["--sample-key", str(key)]})
    finally:
        stop.set()
        for t in rogues:
            t.join(10)
    r = nocert[0]
    print(f"\nrogue puts: {tally}; slave master_in: pushed {s['_slave']['master_in']['pushed']}, "
          f"accepted {s['_slave']['master_in']['accepted']}, duplicates {s['ms']['duplicates']}, "
          f"rejected {s['ms']['rejected']} {s['ms']['rejected_reasons']}; "
          f"the no-certificate client said: {r.stderr.strip()}")
    assert r.returncode == 3
    assert "certificate" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert tally.get("viewer", 0) > 50 and tally.get("slave", 0) > 50 and tally.get("channel", 0) > 50
    mi = s["_slave"]["master_in"]
    # every sample the slave buffered came from the operator through the channel: one per step
    assert mi["pushed"] == mi["accepted"] <= s["steps"]
    assert s["ms"]["duplicates"] == 0
    # the channel certificate's forgeries on ms/rx arrive and are refused (half of its puts: those on
    # ms/tx the router drops); all that were put while the slave listened
    assert s["ms"]["rejected_reasons"] == {"unsigned": s["ms"]["rejected"]}
    assert tally["channel"] // 4 < s["ms"]["rejected"] <= tally["channel"] // 2
    _check_reproduces(s)
