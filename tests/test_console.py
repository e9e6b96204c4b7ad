"""The console's server (operator/console.py) over a real WebSocket on 127.0.0.1, and the channel's
acceptance of live network changes (channel/emulator.py::NetControl): every refusal counted under
its reason, nothing bad reaching the hand."""

from __future__ import annotations

import asyncio
import json
import math
import threading
import urllib.error
import urllib.request
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
from teleop.channel.emulator import NetControl
from teleop.operator.console import MAX_MSG, ConsoleServer
from teleop.shared.core.auth import SampleAuth
from teleop.shared.core.hand import CouplingConfig
from teleop.shared.core.impairments import Impairment, ImpairmentConfig, NetSetting
from teleop.shared.core.link import ImpairedLink
from teleop.shared.runtime.node import Start
from websockets.asyncio.client import connect

HELLO = {"rail": [-1.5, 1.5], "net_control": True}


@pytest.fixture
def server():
    nets: list = []
    stops: list = []
    s = ConsoleServer(CouplingConfig(), HELLO, port=0, on_net=lambda d, st: nets.append((d, st)),
                      on_stop=lambda: stops.append(1))
    s.start()
    s.nets, s.stops = nets, stops
    yield s
    s.close()


def _ws(url: str) -> str:
    return url.replace("http://", "ws://").split("?")[0] + "ws"


async def _recv_type(ws, kind: str, timeout: float = 5.0) -> dict:
    while True:
        m = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        if m["type"] == kind:
            return m


async def _until(cond, timeout: float = 10.0) -> None:
    for _ in range(int(timeout / 0.02)):
        if cond():
            return
        await asyncio.sleep(0.02)
    raise AssertionError("condition not met in time")


async def _settle(server: ConsoleServer, key: str, want: int, timeout: float = 5.0) -> None:
    for _ in range(int(timeout / 0.02)):
        if server.refused[key] >= want:
            return
        await asyncio.sleep(0.02)


def test_the_page_is_served_and_other_paths_are_not(server):
    body = urllib.request.urlopen(server.url, timeout=5).read().decode()
    assert "<canvas" in body and "teleopConsole" in body
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(server.url + "secret.txt", timeout=5)
    assert e.value.code == 404


def test_roles_hand_and_every_refusal_counted(server):
    async def go():
        async with connect(_ws(server.url)) as a, connect(_ws(server.url)) as b:
            assert (await _recv_type(a, "hello"))["role"] == "control"
            assert (await _recv_type(b, "hello"))["role"] == "view"
            await a.send(json.dumps({"type": "hand", "seq": 1, "x": 0.25, "ts": 1.0, "src": "mouse"}))
            await b.send(json.dumps({"type": "hand", "seq": 1, "x": -0.5, "ts": 1.0, "src": "mouse"}))
            bad = [b"\x00binary", "{not json", json.dumps([1, 2]), json.dumps({"type": "hand", "seq": 2, "x": "0.1"}),
                   json.dumps({"type": "hand", "seq": 3, "x": 9.0, "ts": 0}),
                   json.dumps({"type": "hand", "seq": 1, "x": 0.1, "ts": 0}),
                   json.dumps({"type": "hand", "seq": 4, "x": float("nan"), "ts": 0}).replace("NaN", "NaN"),
                   json.dumps({"type": "warp"}), "x" * (MAX_MSG + 1),
                   json.dumps({"type": "net", "dir": "ms", "delay_s": 0.1, "jitter_s": 0.5, "loss": 0.0}),
                   json.dumps({"type": "net", "dir": "up", "delay_s": 0.1, "jitter_s": 0.0, "loss": 0.0})]
            for m in bad:
                await a.send(m)
            await b.send(json.dumps({"type": "claim"}))  # the first page holds the hand: refused
            await a.send(json.dumps({"type": "net", "dir": "sm", "delay_s": 2.0, "jitter_s": 0.1, "loss": 0.05}))
            await _settle(server, "claim_refused", 1)
            await _until(lambda: server.nets)  # a's messages are handled in order: the last one is in
    asyncio.run(go())
    asyncio.run(_until(lambda: math.isfinite(server.letgo_t)))  # the server saw the page close
    r = server.refused
    assert server.hand is not None and server.hand.x == 0.25  # the view-only page's hand never got in
    assert r["not_in_control"] == 1 and r["binary"] == 1 and r["oversized"] == 1
    assert r["malformed"] == 4 and r["outside_rail"] == 1 and r["old_seq"] == 1 and r["unknown_type"] == 1
    assert r["bad_net"] == 2 and r["claim_refused"] == 1
    assert server.nets == [("sm", NetSetting(2.0, 0.1, 0.05))]
    assert math.isfinite(server.letgo_t)  # the controlling page closed: its hand let go


def test_a_flood_is_cut_and_the_page_stays_connected(server):
    """2000 hand samples at once: the bucket lets BURST through and RATE_HZ after that, the rest is
    counted as a flood; every message is accounted for, and the page is still connected after it."""
    import time

    from teleop.operator.console import BURST, RATE_HZ

    async def go():
        async with connect(_ws(server.url)) as a:
            await _recv_type(a, "hello")
            t0 = time.monotonic()
            for i in range(2000):
                await a.send(json.dumps({"type": "hand", "seq": i + 1, "x": 0.1, "ts": 0.0}))
            await _until(lambda: server.refused["flood"] + server.accepted == 2000)
            elapsed = time.monotonic() - t0
            await a.send(json.dumps({"type": "letgo"}))  # still connected, still heard
            await _until(lambda: server.refused["flood"] + server.accepted == 2001)
            return server.refused["flood"], server.accepted, elapsed
    flood, accepted, elapsed = asyncio.run(go())
    assert flood > 0 and BURST <= accepted <= BURST + RATE_HZ * (elapsed + 0.1) + 1, (flood, accepted, elapsed)


def test_a_page_that_connects_after_the_hand_let_go_takes_control(server):
    async def go():
        async with connect(_ws(server.url)) as a:
            assert (await _recv_type(a, "hello"))["role"] == "control"
            server.publish({"type": "state", "n": 1, "hand": "held", "x_m": 0.0})
            async with connect(_ws(server.url)) as b:
                assert (await _recv_type(b, "hello"))["role"] == "view"  # the hand holds: view-only
            server.publish({"type": "state", "n": 2, "hand": "free", "x_m": 0.0})
            async with connect(_ws(server.url)) as c:
                assert (await _recv_type(c, "hello"))["role"] == "control"  # let go: the newcomer drives
                assert (await _recv_type(a, "role"))["role"] == "view"
    asyncio.run(go())


def test_claim_after_the_hand_is_free_and_states_reach_both_pages(server):
    async def go():
        async with connect(_ws(server.url)) as a, connect(_ws(server.url)) as b:
            await _recv_type(a, "hello")
            await _recv_type(b, "hello")
            server.publish({"type": "state", "n": 5, "hand": "free", "x_m": 0.5})
            sa, sb = await _recv_type(a, "state"), await _recv_type(b, "state")
            assert sa["role"] == "control" and sb["role"] == "view" and sb["x_m"] == 0.5
            await b.send(json.dumps({"type": "claim"}))
            assert (await _recv_type(b, "role"))["role"] == "control"
            assert (await _recv_type(a, "role"))["role"] == "view"
            await b.send(json.dumps({"type": "stop"}))
            await _until(lambda: server.stops)
    asyncio.run(go())
    assert server.stops == [1]


def test_another_address_needs_tls_and_a_token():
    with pytest.raises(ValueError, match="TLS"):
        ConsoleServer(CouplingConfig(), HELLO, bind="0.0.0.0", port=0)


def test_a_token_guards_the_page():
    s = ConsoleServer(CouplingConfig(), HELLO, port=0, token="t0k")
    url = s.start()
    try:
        assert url.endswith("?token=t0k")
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(url.split("?")[0], timeout=5)
        assert e.value.code == 403
        assert urllib.request.urlopen(url, timeout=5).status == 200
        assert s.refused["bad_token"] == 1
    finally:
        s.close()


# ---- the channel's side -------------------------------------------------------------------------

class _Dir:
    def __init__(self, cfg: ImpairmentConfig):
        self.cv = threading.Condition()
        self.imp = Impairment(cfg, 1)
        self.max_k = 10


def _channel(sealed: bool, ring: SampleAuth | None):
    start = Start(0.0, 100, "orchestrator", b"n" * 16, sealed, None, "operator")
    events: list = []
    node = SimpleNamespace(run_start=start, key_ring=ring, keys=SimpleNamespace(name="s1"),
                           event=lambda kind, detail, n=None: events.append((kind, n)))
    cfg = {"ms": ImpairmentConfig(delay_s=1.0), "sm": ImpairmentConfig(delay_s=1.0)}
    dirs = {k: _Dir(c) for k, c in cfg.items()}
    return NetControl(node, dirs, cfg), dirs, events, start


def _msg(start: Start, seq: int, k: int, sender: str = "operator", **setting) -> dict:
    return {"cmd": "net", "from": sender, "nonce": start.nonce, "seq": seq, "k": k, "dir": "ms",
            "delay_s": 0.5, "jitter_s": 0.0, "loss": 0.1, **setting}


def test_net_control_accepts_only_the_sealed_change_of_the_console():
    ring = SampleAuth(bytes(range(32)))
    net, dirs, events, st = _channel(True, ring)

    def sealed(m: dict, key: SampleAuth = ring, direction: str = "netctl") -> bytes:
        return key.bind("s1", st.nonce, direction).seal(msgpack.packb(m, use_bin_type=True))

    m = _msg(st, 1, 20)
    assert net.on_msg(msgpack.packb(m), m) == "unsigned"
    other = SampleAuth(bytes(range(1, 33)))
    assert net.on_msg(sealed(m, other), m) == "bad_mac"
    assert net.on_msg(sealed(m, direction="ctl"), m) == "bad_mac"  # a start's seal is not a change's
    assert net.on_msg(sealed(_msg(st, 1, 20, "slave")), _msg(st, 1, 20, "slave")) == "net_not_allowed"
    assert net.on_msg(sealed(m), {**m, "nonce": b"x" * 16}) == "not_this_run"
    assert net.on_msg(sealed(_msg(st, 1, 5)), _msg(st, 1, 5)) == "past_step"
    bad = _msg(st, 1, 20, jitter_s=0.9)
    assert net.on_msg(sealed(bad), bad) == "bad_net"
    assert net.on_msg(sealed(m), m) is None
    assert net.on_msg(sealed(m), m) == "replayed"
    assert events == [("net_change", 20)]
    assert net.changes[0]["k"] == 20 and net.changes[0]["setting"] == {"delay_s": 0.5, "jitter_s": 0.0, "loss": 0.1}
    # applied from step 20 on, by step index
    imp = dirs["ms"].imp
    assert imp.process(19, 0.0, 0.0, k=19) == [1.0]
    assert imp.config.delay_s == 1.0  # not before its step
    imp.process(20, 0.0, 0.0, k=20)
    assert imp.config.delay_s == 0.5 and imp.config.loss.p == 0.1 and [k for k, _ in imp.applied] == [20]


def test_a_keyless_channel_refuses_changes_in_a_sealed_run():
    net, _, _, st = _channel(True, None)
    m = _msg(st, 1, 20)
    assert net.on_msg(b"", m) == "unverifiable"


def test_offline_link_applies_the_changes_at_the_same_step():
    """ImpairedLink (teleop sim) with a change at k = 50 gives each sample the delay the channel's
    Impairment gives it when the change is scheduled there."""
    base = ImpairmentConfig(delay_s=0.2)
    new = NetSetting(0.6, 0.1, 0.0).apply(base)
    link = ImpairedLink(base, 3, d=20, Ts=0.05, changes=[(50, new)])
    ref = Impairment(base, 3)
    ref.schedule(50, new)
    for k in range(1, 100):
        link.put(k, np.zeros(2))
        t = ref.process(k, (k - 1) * 0.05, (k - 1) * 0.05)
        assert link._by_k[k][0] == pytest.approx(min(t))
    assert [k for k, _ in link.imp.applied] == [50]
    delays = [link._by_k[k][0] - (k - 1) * 0.05 for k in range(1, 100)]
    assert max(delays[:49]) == pytest.approx(0.2) and min(delays[49:]) >= 0.5 - 1e-12


def test_the_console_over_tls_with_a_token(tmp_path):
    """Across machines (docs/console.md): the deployment's certificates (deploy/certs/make-certs.sh) and
    the run's token. On 127.0.0.1 here (the test sends nothing elsewhere); the same server refuses any
    address but loopback without TLS and a token (test above)."""
    import ssl
    import subprocess
    from pathlib import Path

    certs = tmp_path / "certs"
    root = Path(__file__).resolve().parent.parent
    subprocess.run([str(root / "deploy" / "certs" / "make-certs.sh"), str(certs)], check=True, capture_output=True,
                   env={"ROLES": "operator", "PATH": "/usr/bin:/bin"}, timeout=60)
    s = ConsoleServer(CouplingConfig(), HELLO, port=0, token="one-time",
                      tls=(certs / "operator.pem", certs / "operator-key.pem"))
    url = s.start()
    try:
        assert url.startswith("https://127.0.0.1:") and url.endswith("?token=one-time")
        ctx = ssl.create_default_context(cafile=str(certs / "ca.pem"))
        assert "teleopConsole" in urllib.request.urlopen(url, context=ctx, timeout=5).read().decode()
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(url.split("?")[0], context=ctx, timeout=5)
        with pytest.raises(urllib.error.URLError):  # a client that does not trust the deployment's CA
            urllib.request.urlopen(url, context=ssl.create_default_context(), timeout=5)

        async def go():
            ws_url = url.replace("https://", "wss://").replace("/?", "/ws?")
            async with connect(ws_url, ssl=ctx) as ws:
                assert (await _recv_type(ws, "hello"))["role"] == "control"
            with pytest.raises(Exception):  # noqa: B017 - refused at the handshake (403), whatever the exception
                async with connect(ws_url.split("?")[0], ssl=ctx) as ws:
                    await ws.recv()
        asyncio.run(go())
        assert s.refused["bad_token"] >= 2
    finally:
        s.close()


# ---- the front door: teleop run --console / teleop console ---------------------------------------

def _run_args(*argv: str):
    import argparse

    from teleop.shared.commands.orchestrate import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(list(argv))


def test_run_console_front_door():
    from pathlib import Path

    from teleop.shared.commands.orchestrate import _child_cmd, check_inputs

    a = _run_args("--console")
    check_inputs(a)
    # a run until stopped (at most an hour), holds allowed, the DGPC that plans within the limits
    assert a.duration == 3600.0 and a.allow_hold and a.controller == "dgpc-qp"
    a.viewer_web_url = "http://127.0.0.1:9/?url=x"
    cmd = _child_cmd("operator", a, "tcp/127.0.0.1:1", "n", Path("."), "r", None)
    i = cmd.index("--console-port")
    assert "--console" in cmd and cmd[i + 1] == "8770" and cmd[cmd.index("--viewer-url") + 1] == a.viewer_web_url
    assert "--console" not in _child_cmd("slave", a, "tcp/127.0.0.1:1", "n", Path("."), "r", None)
    b = _run_args("--console", "--controller", "dgpc")  # asked for: kept
    check_inputs(b)
    assert b.controller == "dgpc"
    for argv, why in ((("--console", "--force-csv", "f.csv"), "exclude"),
                      (("--console", "--console-bind", "0.0.0.0"), "TLS")):
        with pytest.raises(ValueError, match=why):
            check_inputs(_run_args(*argv))
