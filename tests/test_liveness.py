"""Peer liveness: the pure state machine, detection times with real processes over a real router
(kill -9, SIGSTOP/SIGCONT, restart), the link lease of the sessions we open, and the access control
of the liveliness tokens (deploy/zenoh/mtls/router.json5). `pytest -s` prints the measured times."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from teleop.shared.commands.orchestrate import free_port
from teleop.shared.runtime.liveness import PEER_BACK, PEER_LOST, PEER_SEEN, PeerStates, PeerWatch, alive_key
from teleop.shared.runtime.session import LEASE_MS, SessionOptions, open_session

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
NAME = "live"


# ------------------------------------------------------------------------------------------- pure
def test_peer_states_events() -> None:
    ps = PeerStates(["channel", "slave"])
    assert ps.alive("slave") is None and ps.alive("nobody") is None
    assert ps.observe(1.0, "slave", True)["kind"] == PEER_SEEN
    assert ps.observe(1.1, "slave", True) is None  # a repeated put changes nothing
    assert ps.observe(1.2, "operator", True) is None  # not watched (e.g. our own token)
    assert ps.observe(2.0, "slave", False) == {"t_wall": 2.0, "role": "slave", "kind": PEER_LOST}
    assert ps.observe(2.1, "slave", False) is None
    back = ps.observe(2.5, "slave", True)
    assert back["kind"] == PEER_BACK and back["down_s"] == pytest.approx(0.5)
    assert ps.alive("slave") is True and ps.alive("channel") is None
    assert ps.observe(3.0, "channel", False) is None  # gone before ever seen: no event
    assert ps.alive("channel") is False
    assert [e["kind"] for e in ps.drain()] == [PEER_SEEN, PEER_LOST, PEER_BACK]
    assert ps.drain() == []
    ps.observe(4.0, "slave", False)
    snap = ps.snapshot(t_wall=5.0)
    assert snap["slave"] == {"alive": False, "lost": 2, "down_s": pytest.approx(0.5 + 1.0)}
    assert snap["channel"] == {"alive": False, "lost": 0, "down_s": 0.0}


def test_alive_key() -> None:
    assert alive_key("lab1", "slave") == "teleop/lab1/alive/slave"


def test_sessions_we_open_have_the_short_lease(tmp_path: Path) -> None:
    """build_config sets a 1 s lease (keep-alive every 250 ms) unless the config file sets one."""
    cfg = SessionOptions(mode="client", connect=["tcp/127.0.0.1:7447"]).build_config()
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == LEASE_MS == 1000
    assert json.loads(cfg.get_json("transport/link/tx/keep_alive")) == 4
    f = tmp_path / "c.json5"
    f.write_text('{ mode: "client", transport: { link: { tx: { lease: 3000 } } } }')
    assert json.loads(SessionOptions(config_file=f).build_config().get_json("transport/link/tx/lease")) == 3000
    for p in sorted((DEPLOY / "zenoh").rglob("*.json5")):
        c = SessionOptions(config_file=p).build_config()
        assert json.loads(c.get_json("transport/link/tx/lease")) == 1000, p
        assert json.loads(c.get_json("transport/link/tx/keep_alive")) == 4, p


# ------------------------------------------------------------------------------- real processes
HOLDER = """
import json, sys, threading
from pathlib import Path
from teleop.shared.runtime.liveness import Liveness
from teleop.shared.runtime.node import ROLES
from teleop.shared.runtime.session import SessionOptions, open_session
ep, name, role = sys.argv[1:4]
kw = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {"mode": "client"}
kw = {k: Path(v) if k in ("config_file", "tls_ca", "tls_cert", "tls_key") else v for k, v in kw.items()}
with open_session(SessionOptions(connect=[ep], **kw), role, timeout_s=10) as s:
    lv = Liveness(s, name, role, ROLES)
    print("ready", flush=True)
    threading.Event().wait(600)
"""


def _holder(ep: str, role: str, opts: dict | None = None) -> subprocess.Popen:
    extra = [json.dumps(opts)] if opts else []
    p = subprocess.Popen([sys.executable, "-c", HOLDER, ep, NAME, role, *extra], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    return p


def _wait_event(watch: PeerWatch, got: list[dict], role: str, kind: str, timeout: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got += watch.drain_events()
        for e in got:
            if e["role"] == role and e["kind"] == kind and not e.get("_used"):
                e["_used"] = True
                return e
        time.sleep(0.002)
    raise AssertionError(f"no {kind} for {role} within {timeout} s: {got}")


@pytest.fixture
def router() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(SessionOptions(mode="router", listen=[ep]), "router"):
        yield ep


def test_detection_times_kill_stop_restart(router: str) -> None:
    """Two holder processes (slave, channel) through a router, watched from a third session:
    kill -9 -> peer_lost within a few ms (the router sees the connection close); SIGSTOP -> peer_lost
    after about the 1 s lease; SIGCONT -> peer_back; a restarted process -> peer_back."""
    procs: list[subprocess.Popen] = []
    with open_session(SessionOptions(mode="client", connect=[router]), "operator") as s:
        try:
            procs.append(_holder(router, "slave"))
            procs.append(_holder(router, "channel"))
            slave, channel = procs
            watch = PeerWatch(s, NAME, ["slave", "channel"])
            got: list[dict] = []
            _wait_event(watch, got, "slave", PEER_SEEN)  # already up: seen through the history
            _wait_event(watch, got, "channel", PEER_SEEN)
            assert watch.alive("slave") and watch.alive("channel")

            t0 = time.time()
            slave.send_signal(signal.SIGKILL)
            kill_s = _wait_event(watch, got, "slave", PEER_LOST)["t_wall"] - t0
            slave.wait()
            assert watch.alive("slave") is False

            time.sleep(0.3)
            t0 = time.time()
            channel.send_signal(signal.SIGSTOP)
            stop_s = _wait_event(watch, got, "channel", PEER_LOST)["t_wall"] - t0
            time.sleep(0.5)
            t0 = time.time()
            channel.send_signal(signal.SIGCONT)
            back = _wait_event(watch, got, "channel", PEER_BACK)
            cont_s = back["t_wall"] - t0

            t0 = time.time()
            procs.append(_holder(router, "slave"))  # restarted
            restart_s = _wait_event(watch, got, "slave", PEER_BACK)["t_wall"] - t0
            assert watch.alive("slave") and watch.alive("channel")
            snap = watch.snapshot()
            watch.close()
        finally:
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGCONT)
                    p.kill()
                    p.wait()
    print(f"\nliveness via a router, lease {LEASE_MS} ms: kill -9 -> peer_lost {kill_s * 1e3:.1f} ms; "
          f"SIGSTOP -> peer_lost {stop_s * 1e3:.0f} ms; SIGCONT -> peer_back {cont_s * 1e3:.0f} ms "
          f"(was down {back['down_s']:.2f} s); restart -> peer_back {restart_s * 1e3:.0f} ms "
          f"(includes the interpreter's start); snapshot {snap}")
    assert 0 <= kill_s < 1.0
    assert 0.3 < stop_s < 3.0  # about the lease, not immediately and not Zenoh's default 10 s
    assert cont_s < 3.0 and restart_s < 10.0
    assert snap["slave"]["lost"] == 1 and snap["channel"]["lost"] == 1


def test_node_holds_its_token_and_watches_the_others(router: str) -> None:
    """Node.__init__ declares teleop/<name>/alive/<role> and watches the other roles (Node.liveness)."""
    import argparse

    from teleop.shared.runtime.node import Node, add_common_args

    p = argparse.ArgumentParser()
    add_common_args(p, "slave")
    args = p.parse_args(["--scenario", "fast", "--name", NAME, "--insecure", "--mode", "client", "--connect", router,
                         "--no-rerun"])
    node = Node("slave", args)
    try:
        assert node.realtime == {"requested": False}
        with open_session(SessionOptions(mode="client", connect=[router]), "operator") as s:
            watch = PeerWatch(s, NAME, ["slave"])
            got: list[dict] = []
            _wait_event(watch, got, "slave", PEER_SEEN)
            tok = s.liveliness().declare_token(alive_key(NAME, "operator"))
            deadline = time.monotonic() + 5
            while node.liveness.alive("operator") is not True and time.monotonic() < deadline:
                time.sleep(0.01)
            assert node.liveness.alive("operator") is True and node.liveness.alive("channel") is None
            tok.undeclare()
            node.close()
            node = None
            _wait_event(watch, got, "slave", PEER_LOST)
            watch.close()
    finally:
        if node is not None:
            node.close()


def test_a_leading_node_counts_the_status_messages_it_cannot_read(router: str) -> None:
    """Status is unsealed: garbage there is counted (Node.status_unreadable) and the wait goes on."""
    import argparse

    import msgpack
    from teleop.shared.runtime.node import Node, add_common_args

    p = argparse.ArgumentParser()
    add_common_args(p, "operator")
    args = p.parse_args(["--scenario", "fast", "--name", "unreadable", "--insecure", "--mode", "client",
                         "--connect", router, "--no-rerun", "--lead", "--wait-start", "1.5"])
    node = Node("operator", args)
    try:
        assert node.status_unreadable == 0
        with open_session(SessionOptions(mode="client", connect=[router]), "slave") as s:
            key = node.keys.status("slave")
            threading.Timer(0.5, lambda: [s.put(key, b) for b in (b"\xc1", msgpack.packb([1, 2]),
                                                                  msgpack.packb({"state": "busy"}))]).start()
            assert node.wait_start(peers=["slave"]) is None  # never ready: the wait ends at --wait-start
        assert node.status_unreadable == 2  # not msgpack, not a map; the well-formed one is read
    finally:
        node.close()


# ----------------------------------------------------------------------------- access control
@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("live-certs")
    subprocess.run(["bash", str(DEPLOY / "certs" / "make-certs.sh"), str(d)], check=True, capture_output=True)
    return d


def _mtls(certs: Path, ep: str, role: str) -> SessionOptions:
    return SessionOptions(config_file=DEPLOY / "zenoh" / "mtls" / f"{role}.json5", connect=[ep],
                          tls_ca=certs / "ca.pem", tls_cert=certs / f"{role}.pem", tls_key=certs / f"{role}-key.pem")


class Seen:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.keys: dict[str, str] = {}

    def cb(self) -> Callable[[zenoh.Sample], None]:
        def on(s: zenoh.Sample) -> None:
            with self.lock:
                self.keys[str(s.key_expr)] = str(s.kind).rsplit(".", 1)[-1]
        return on

    def alive(self) -> set[str]:
        with self.lock:
            return {k.rsplit("/", 1)[-1] for k, v in self.keys.items() if v == "PUT"}


WATCHERS = ("operator", "channel", "slave", "viewer")
PROCESS_ROLES = ("operator", "channel", "slave")


def test_liveliness_access_control(certs: Path) -> None:
    """Through the mTLS router with its ACL: a certificate may hold only its own role's token (a
    slave certificate cannot make the operator look alive, the viewer holds none); every role and the
    viewer may watch them (subscriber with history, and a liveliness query)."""
    ep = f"tls/127.0.0.1:{free_port()}"
    ropts = SessionOptions(config_file=DEPLOY / "zenoh" / "mtls" / "router.json5", listen=[ep],
                           tls_ca=certs / "ca.pem", tls_cert=certs / "router.pem", tls_key=certs / "router-key.pem")
    sessions: list[zenoh.Session] = []
    with open_session(ropts, "router"):
        try:
            def session(role: str) -> zenoh.Session:
                sessions.append(open_session(_mtls(certs, ep, role), role))
                return sessions[-1]

            # observers: sessions that declare nothing themselves, one per certificate
            seen = {w: Seen() for w in WATCHERS}
            observers = {w: session(w) for w in WATCHERS}
            subs = [observers[w].liveliness().declare_subscriber(alive_key(NAME, "*"), seen[w].cb(), history=True)
                    for w in WATCHERS]
            # impostors: every certificate declares the tokens of the OTHER roles
            tokens = []
            for cert in WATCHERS:
                s = session(cert)
                tokens += [s.liveliness().declare_token(alive_key(NAME, r)) for r in PROCESS_ROLES if r != cert]
            time.sleep(1.0)
            forged = {w: seen[w].alive() for w in WATCHERS}
            # the real ones: each process role its own token
            for r in PROCESS_ROLES:
                tokens.append(session(r).liveliness().declare_token(alive_key(NAME, r)))
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and any(seen[w].alive() != set(PROCESS_ROLES) for w in WATCHERS):
                time.sleep(0.05)
            real = {w: seen[w].alive() for w in WATCHERS}
            # a watcher that starts now sees them through the history / a liveliness query
            late = Seen()
            subs.append(observers["viewer"].liveliness().declare_subscriber(alive_key(NAME, "*"), late.cb(),
                                                                           history=True))
            queried = {}
            for w in WATCHERS:
                replies = observers[w].liveliness().get(alive_key(NAME, "*"), timeout=2.0)
                queried[w] = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
            time.sleep(0.3)
            late_seen = late.alive()
            for x in subs + tokens:
                x.undeclare()
        finally:
            for s in sessions:
                s.close()
    print(f"\nliveliness ACL: forged tokens seen {forged}; real tokens seen {real}; "
          f"late subscriber (viewer) {late_seen}; liveliness queries {queried}")
    assert forged == {w: set() for w in WATCHERS}
    assert real == {w: set(PROCESS_ROLES) for w in WATCHERS}
    assert late_seen == set(PROCESS_ROLES)
    assert queried == {w: set(PROCESS_ROLES) for w in WATCHERS}


def test_lease_expiry_through_mtls(certs: Path) -> None:
    """With the deploy mTLS configs (router + slave), a SIGSTOP'd slave is lost after about 1 s too."""
    ep = f"tls/127.0.0.1:{free_port()}"
    ropts = SessionOptions(config_file=DEPLOY / "zenoh" / "mtls" / "router.json5", listen=[ep],
                           tls_ca=certs / "ca.pem", tls_cert=certs / "router.pem", tls_key=certs / "router-key.pem")
    slave_opts = {"config_file": str(DEPLOY / "zenoh" / "mtls" / "slave.json5"), "tls_ca": str(certs / "ca.pem"),
                  "tls_cert": str(certs / "slave.pem"), "tls_key": str(certs / "slave-key.pem")}
    with open_session(ropts, "router"), open_session(_mtls(certs, ep, "operator"), "operator") as s:
        p = _holder(ep, "slave", slave_opts)
        try:
            watch = PeerWatch(s, NAME, ["slave"])
            got: list[dict] = []
            _wait_event(watch, got, "slave", PEER_SEEN)
            t0 = time.time()
            p.send_signal(signal.SIGSTOP)
            stop_s = _wait_event(watch, got, "slave", PEER_LOST)["t_wall"] - t0
            t1 = time.time()
            p.send_signal(signal.SIGCONT)
            back_s = _wait_event(watch, got, "slave", PEER_BACK)["t_wall"] - t1
            watch.close()
        finally:
            p.send_signal(signal.SIGCONT)
            p.kill()
            p.wait()
    print(f"\nmTLS + ACL: SIGSTOP'd slave lost after {stop_s * 1e3:.0f} ms, back {back_s * 1e3:.0f} ms after SIGCONT")
    assert 0.3 < stop_s < 3.0 and back_s < 3.0
