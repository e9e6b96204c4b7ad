"""Real Zenoh on loopback: a Python router with mutual TLS and the access control of
deploy/zenoh/mtls/router.json5, clients configured from deploy/zenoh/mtls/<role>.json5.

(a) no client certificate -> open_session raises SessionError with a one-line reason;
(b) a valid certificate of another role (viewer, channel) puts on teleop/<name>/ms/tx -> the slave gets nothing;
(c) the operator's puts arrive. Plus the full put/subscribe matrix, clocks and status keys.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from teleop.shared.commands.orchestrate import free_port
from teleop.shared.runtime.procs import stop_process
from teleop.shared.runtime.session import ClockClient, SessionError, SessionOptions, open_session, serve_clock

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
NAME = "sec"
N = 20  # puts per (sender, key)
ROLES = ("operator", "channel", "slave", "viewer")
SERVERS = ("operator", "channel", "slave")  # each serves teleop/<name>/results/<own role>/** (issue 13)


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("sec-certs")
    subprocess.run(["bash", str(DEPLOY / "certs" / "make-certs.sh"), str(d)], check=True, capture_output=True)
    subprocess.run(["bash", str(DEPLOY / "certs" / "make-certs.sh"), str(d / "rogue")], check=True,
                   capture_output=True)
    return d


def zenohd_binary() -> str | None:
    """TELEOP_ZENOHD, zenohd on PATH, or where `cargo install` puts it (scripts/install-test-tools)."""
    cargo = Path.home() / ".cargo" / "bin" / "zenohd"
    return (os.environ.get("TELEOP_ZENOHD") or shutil.which("zenohd")
            or (str(cargo) if os.access(cargo, os.X_OK) else None))


@pytest.fixture(scope="module", params=["python-router", "zenohd"])
def router(request: pytest.FixtureRequest, certs: Path) -> Iterator[str]:
    """The same deploy config served by the embedded Python router and, when installed, by zenohd
    (`cargo install zenohd --version 1.10.2 --locked`; or TELEOP_ZENOHD=/path/to/zenohd)."""
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    config = DEPLOY / "zenoh" / "mtls" / "router.json5"
    if request.param == "python-router":
        opts = SessionOptions(config_file=config, listen=[ep], tls_ca=certs / "ca.pem",
                              tls_cert=certs / "router.pem", tls_key=certs / "router-key.pem")
        with open_session(opts, "router"):
            yield ep
        return
    zenohd = zenohd_binary()
    if zenohd is None:
        pytest.skip("zenohd not installed (scripts/install-test-tools builds it: cargo install zenohd --version 1.10.2 --locked)")
    tls = {"root_ca_certificate": "ca.pem", "listen_certificate": "router.pem", "listen_private_key": "router-key.pem"}
    cmd = [zenohd, "-c", str(config), "-l", ep]
    for k, f in tls.items():
        cmd.append(f"--cfg=transport/link/tls/{k}:{json.dumps(str(certs / f))}")
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and p.poll() is None:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        if p.poll() is not None:
            pytest.fail(f"zenohd exited: {p.stderr.read()[-2000:]}")
        yield ep
    finally:
        stop_process(p, 10)


def client_opts(certs: Path, ep: str, cert_role: str | None) -> SessionOptions:
    """Client options from the deploy config of cert_role (viewer's when no certificate)."""
    cfg = DEPLOY / "zenoh" / "mtls" / f"{cert_role or 'viewer'}.json5"
    if cert_role is None:
        # A client that has the CA but no certificate: start from a config without one.
        return SessionOptions(mode="client", connect=[ep], tls_ca=certs / "ca.pem")
    return SessionOptions(config_file=cfg, connect=[ep], tls_ca=certs / "ca.pem",
                          tls_cert=certs / f"{cert_role}.pem", tls_key=certs / f"{cert_role}-key.pem")


class Inbox:
    """Counts received samples by (subscriber, key, sender-tag)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.counts: Counter[tuple[str, str, str]] = Counter()

    def cb(self, who: str):
        def on_sample(s: zenoh.Sample) -> None:
            with self.lock:
                self.counts[(who, str(s.key_expr), s.payload.to_bytes().decode())] += 1
        return on_sample

    def total(self, who: str, key: str | None = None, sender: str | None = None) -> int:
        with self.lock:
            return sum(n for (w, k, snd), n in self.counts.items()
                       if w == who and (key is None or k == key) and (sender is None or snd == sender))


def wait_for(pred, timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


# ------------------------------------------------------------------------------------------- (a)
def test_a_client_without_certificate_is_refused(certs: Path, router: str) -> None:
    with pytest.raises(SessionError) as e:
        open_session(client_opts(certs, router, None), "operator")
    msg = str(e.value)
    print(f"\n(a) no certificate: {msg}")
    assert "\n" not in msg
    assert msg == (f"operator: cannot connect to {router}: router refused the TLS handshake "
                   f"(client certificate missing: pass --tls-cert and --tls-key)")
    # Not only our probe: Zenoh itself cannot open that session either.
    cfg = client_opts(certs, router, None).build_config()
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg).close()


def test_a_certificate_of_another_ca_is_refused(certs: Path, router: str) -> None:
    r = certs / "rogue"
    opts = SessionOptions(mode="client", connect=[router], tls_ca=r / "ca.pem", tls_cert=r / "operator.pem",
                          tls_key=r / "operator-key.pem")
    with pytest.raises(SessionError) as e:
        open_session(opts, "operator")
    print(f"\n(a) foreign CA: {e.value}")
    assert "the router's certificate is not signed by CA" in str(e.value)
    # Trusting our CA but showing the rogue certificate: refused locally before any traffic...
    opts = SessionOptions(mode="client", connect=[router], tls_ca=certs / "ca.pem", tls_cert=r / "operator.pem",
                          tls_key=r / "operator-key.pem")
    with pytest.raises(SessionError, match="is not signed by CA"):
        open_session(opts, "operator")
    # ... and by the router when the local checks are bypassed.
    with pytest.raises(zenoh.ZError):
        zenoh.open(opts.build_config()).close()


# ------------------------------------------------------------------------------------- (b), (c)
def test_b_c_only_the_operator_reaches_the_slave(certs: Path, router: str) -> None:
    key = f"teleop/{NAME}/ms/tx"
    inbox = Inbox()
    with open_session(client_opts(certs, router, "slave"), "slave") as slave, \
            open_session(client_opts(certs, router, "viewer"), "rogue-viewer") as rogue_viewer, \
            open_session(client_opts(certs, router, "channel"), "rogue-channel") as rogue_channel, \
            open_session(client_opts(certs, router, "operator"), "operator") as operator:
        sub = slave.declare_subscriber(key, inbox.cb("slave"))
        time.sleep(0.5)
        for i in range(N):
            rogue_viewer.put(key, b"viewer")
            rogue_channel.put(key, b"channel")
            operator.put(key, b"operator")
            if i % 5 == 0:
                time.sleep(0.01)
        assert wait_for(lambda: inbox.total("slave", key, "operator") >= N)
        time.sleep(0.3)  # let any stray rogue sample arrive
        sub.undeclare()
    got = {s: inbox.total("slave", key, s) for s in ("viewer", "channel", "operator")}
    print(f"\n(b)/(c) slave received on {key}: {got} (of {N} puts each)")
    assert got == {"viewer": 0, "channel": 0, "operator": N}


# ------------------------------------------------------------------------------------- full matrix
PUT_ALLOWED = {
    "operator": {"ms/tx", "status/operator", "ctl"},
    "slave": {"sm/tx", "status/slave", "ctl"},
    "channel": {"ms/rx", "sm/rx", "status/channel"},
    "viewer": set(),
}
# What each role subscribes to in this test; entries after "|" are NOT allowed to that role.
SUBSCRIBES = {
    "operator": (["sm/rx", "sm/tx", "status/slave", "ctl"], ["ms/rx", "ms/tx"]),
    "slave": (["ms/rx", "ms/tx", "status/operator", "ctl"], ["sm/rx", "sm/tx"]),
    "channel": (["ms/tx", "sm/tx", "ctl"], ["ms/rx", "sm/rx"]),
    "viewer": (["**"], []),
}
SUFFIXES = ["ms/tx", "ms/rx", "sm/tx", "sm/rx", "status/operator", "status/channel", "status/slave", "ctl"]


def test_put_subscribe_matrix(certs: Path, router: str) -> None:
    inbox = Inbox()
    sessions: dict[str, zenoh.Session] = {}
    subs = []
    try:
        for role in ROLES:
            sessions[role] = open_session(client_opts(certs, router, role), role)
        for role, (allowed, denied) in SUBSCRIBES.items():
            for suffix in allowed + denied:
                subs.append(sessions[role].declare_subscriber(f"teleop/{NAME}/{suffix}", inbox.cb(role)))
        time.sleep(0.5)
        for _ in range(N):  # one put per (sender, key) every 60 ms: under the config's ingress limits
            for role in ROLES:  # (control-in: ctl 20/s, status 500/s per connection), which are not tested here
                for suffix in SUFFIXES:
                    sessions[role].put(f"teleop/{NAME}/{suffix}", role.encode())
            time.sleep(0.06)
        expected: Counter[tuple[str, str, str]] = Counter()
        for sub_role, (allowed, denied) in SUBSCRIBES.items():
            for sender, puts in PUT_ALLOWED.items():
                if sender == sub_role:
                    continue  # a session's own puts are delivered locally, outside access control
                for suffix in puts:
                    if suffix in allowed or "**" in allowed:
                        expected[(sub_role, f"teleop/{NAME}/{suffix}", sender)] += N
        assert wait_for(lambda: all(inbox.counts[k] >= n for k, n in expected.items()), 5.0)
        time.sleep(0.3)
    finally:
        for s in subs:
            s.undeclare()
        for s in sessions.values():
            s.close()
    got = Counter({k: n for k, n in inbox.counts.items() if k[0] != k[2]})
    print(f"\nmatrix: {sum(got.values())} samples delivered across roles, {sum(expected.values())} expected")
    for role in ROLES:
        print(f"  {role:8s} got " + ", ".join(f"{k.split('/', 2)[2]}<-{snd}:{n}" for (w, k, snd), n
                                             in sorted(got.items()) if w == role))
    assert got == expected


# ------------------------------------------------------------------------------------------ clocks
def test_clock_queries_through_acl(certs: Path, router: str) -> None:
    with open_session(client_opts(certs, router, "slave"), "slave") as slave, \
            open_session(client_opts(certs, router, "operator"), "operator") as operator, \
            open_session(client_opts(certs, router, "channel"), "channel") as channel, \
            open_session(client_opts(certs, router, "viewer"), "viewer") as viewer:
        q_slave = serve_clock(slave, f"teleop/{NAME}/clock/slave")
        # The operator tries to impersonate the channel's clock: its queryable is never reached.
        q_fake = serve_clock(operator, f"teleop/{NAME}/clock/channel", clock=lambda: time.time() + 100.0)
        time.sleep(0.5)
        op_client = ClockClient(operator, f"teleop/{NAME}/clock/slave", timeout_s=1.0)
        ok = [op_client.exchange() for _ in range(10)]
        assert all(ok)
        assert abs(op_client.estimator.offset_at(time.time())) < 1e-3
        assert ClockClient(viewer, f"teleop/{NAME}/clock/slave", timeout_s=0.3).exchange() is None
        assert ClockClient(slave, f"teleop/{NAME}/clock/channel", timeout_s=0.3).exchange() is None
        # the real channel clock works for the slave
        q_chan = serve_clock(channel, f"teleop/{NAME}/clock/channel")
        time.sleep(0.3)
        ex = ClockClient(slave, f"teleop/{NAME}/clock/channel", timeout_s=1.0).exchange()
        assert ex is not None and abs(ex[1] - ex[0]) < 1.0  # not the +100 s impostor
        for q in (q_slave, q_fake, q_chan):
            q.undeclare()
    rtts = [(t4 - t1) - (t3 - t2) for t1, t2, t3, t4 in ok]
    print(f"\nclock via mTLS router: operator->slave rtt min {min(rtts) * 1e6:.0f} us; viewer query refused; "
          f"impersonated channel clock unreachable")


# --------------------------------------------------------------------------------------- telemetry
def test_telemetry_reaches_a_remote_monitor_by_exact_key(certs: Path, router: str) -> None:
    """The monitor on a monitoring host (viewer certificate) subscribes to teleop/<name>/telemetry/<role>
    by exact key: it gets each role's own telemetry and nothing a role puts on another role's key.
    A second viewer session subscribed only to the wildcard teleop/<name>/** is printed for the record
    (deploy/README.md: the router does not pass a wildcard subscription on to the publishers)."""
    inbox = Inbox()
    with open_session(client_opts(certs, router, "viewer"), "viewer") as viewer, \
            open_session(client_opts(certs, router, "viewer"), "viewer-wildcard") as wild, \
            open_session(client_opts(certs, router, "operator"), "operator") as operator, \
            open_session(client_opts(certs, router, "channel"), "channel") as channel, \
            open_session(client_opts(certs, router, "slave"), "slave") as slave:
        subs = [viewer.declare_subscriber(f"teleop/{NAME}/telemetry/{r}", inbox.cb("viewer")) for r in SERVERS]
        subs.append(wild.declare_subscriber(f"teleop/{NAME}/**", inbox.cb("wildcard")))
        time.sleep(0.5)
        pubs = {(s, r): sess.declare_publisher(f"teleop/{NAME}/telemetry/{r}")
                for s, sess in (("operator", operator), ("channel", channel), ("slave", slave)) for r in SERVERS}
        for _ in range(N):
            for (s, _r), pub in pubs.items():
                pub.put(s.encode())
        assert wait_for(lambda: all(inbox.total("viewer", f"teleop/{NAME}/telemetry/{r}", r) >= N for r in SERVERS))
        time.sleep(0.3)
        for x in [*subs, *pubs.values()]:
            x.undeclare()
    got = {(k.rsplit("/", 1)[1], snd): n for (w, k, snd), n in inbox.counts.items() if w == "viewer"}
    wildcard = {(k.rsplit("/", 1)[1], snd): n for (w, k, snd), n in inbox.counts.items() if w == "wildcard"}
    print(f"\ntelemetry at the viewer by exact key (key, sender): {got}; by wildcard only: {wildcard or 'nothing'}")
    assert got == {(r, r): N for r in SERVERS}


# ----------------------------------------------------------------------------------------- results
QUERIERS = {"viewer", "operator"}  # may query teleop/<name>/results/** and receive the replies


def test_results_queries_through_acl(certs: Path, router: str) -> None:
    """Every process role declares a results queryable for EVERY role (its own and the two others);
    only the one on its own key is routed to. Its own queryable also answers a wide query with a
    forged reply on another role's key, which the router drops (ingress reply). Each of the four
    roles then queries each role's results and all of them at once; replies a session gets from its
    own queryables (in-process, outside access control) are left out."""
    sessions: dict[str, zenoh.Session] = {}
    queryables = []

    def serve(server: str, target: str):
        def on_query(q: zenoh.Query) -> None:
            q.reply(f"teleop/{NAME}/results/{target}/run1/summary", f"{server}".encode())
            if target == server and str(q.key_expr) == f"teleop/{NAME}/results/**":
                for other in SERVERS:
                    if other != server:  # a reply on another role's results key: dropped by the router
                        q.reply(f"teleop/{NAME}/results/{other}/run1/forged", f"{server}".encode())
        return on_query

    def ask(who: str, key: str) -> set[tuple[str, str]]:
        got = set()
        # every reply of every queryable: with the default consolidation a session's own reply on the
        # same key as a remote one (each server also serves the other roles' keys) could replace it,
        # and the filter below then left nothing (the CI flake: "no reply" to the operator)
        for r in sessions[who].get(key, timeout=2.0, target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE):
            if r.ok is not None:
                got.add((str(r.ok.key_expr).split("/", 3)[3], r.ok.payload.to_bytes().decode()))
        return {(k, snd) for k, snd in got if snd != who}

    try:
        for role in ROLES:
            sessions[role] = open_session(client_opts(certs, router, role), role)
        for server in SERVERS:
            for target in SERVERS:
                queryables.append(sessions[server].declare_queryable(f"teleop/{NAME}/results/{target}/**",
                                                                     serve(server, target)))
        # the declarations reach the router asynchronously: wait until the viewer, which may query
        # everything, hears every server's own queryable (rather than a fixed sleep), then ask for real
        everyone = {(f"{r}/run1/summary", r) for r in SERVERS}
        deadline = time.time() + 30
        while not everyone <= ask("viewer", f"teleop/{NAME}/results/**") and time.time() < deadline:
            time.sleep(0.2)
        got = {(who, what): ask(who, f"teleop/{NAME}/results/{what}")
               for who in ROLES for what in (*[f"{r}/**" for r in SERVERS], "**")}
    finally:
        for q in queryables:
            q.undeclare()
        for s in sessions.values():
            s.close()
    expected = {}
    for who in ROLES:
        for what in (*[f"{r}/**" for r in SERVERS], "**"):
            targets = SERVERS if what == "**" else (what.split("/")[0],)
            expected[(who, what)] = ({(f"{r}/run1/summary", r) for r in targets if r != who}
                                     if who in QUERIERS else set())
    print("\nresults queries through the ACL (querier, key -> replies as key<-server):")
    for (who, what), replies in sorted(got.items()):
        print(f"  {who:8s} results/{what:12s} -> " + (", ".join(f"{k}<-{s}" for k, s in sorted(replies)) or "-"))
    assert got == expected


# -------------------------------------------------------------------------------------- netns
NETNS_SLAVE = """
import json, sys, time
from pathlib import Path
from teleop.shared.runtime.session import SessionOptions, open_session, serve_clock
c = Path(sys.argv[1]); ep = sys.argv[2]
opts = SessionOptions(config_file=Path(sys.argv[3]), connect=[ep], tls_ca=c / "ca.pem",
                      tls_cert=c / "slave.pem", tls_key=c / "slave-key.pem")
counts = {}
def on(s):
    tag = s.payload.to_bytes().decode()
    counts[tag] = counts.get(tag, 0) + 1
with open_session(opts, "slave", timeout_s=10) as s:
    sub = s.declare_subscriber("teleop/@NAME@/ms/tx", on)
    q = serve_clock(s, "teleop/@NAME@/clock/slave")
    print("ready", flush=True)
    sys.stdin.readline()
    time.sleep(0.3)
    sub.undeclare(); q.undeclare()
print(json.dumps(counts), flush=True)
""".replace("@NAME@", NAME)

NETNS_PUT = """
import json, sys, time
from pathlib import Path
from teleop.shared.runtime.session import ClockClient, SessionError, SessionOptions, open_session
c = Path(sys.argv[1]); ep = sys.argv[2]; role = sys.argv[3]; n = int(sys.argv[4])
if role == "nocert":
    try:
        open_session(SessionOptions(mode="client", connect=[ep], tls_ca=c / "ca.pem"), "operator").close()
        print(json.dumps({"error": None}))
    except SessionError as e:
        print(json.dumps({"error": str(e)}))
    raise SystemExit(0)
opts = SessionOptions(config_file=Path(sys.argv[5]), connect=[ep], tls_ca=c / "ca.pem",
                      tls_cert=c / f"{role}.pem", tls_key=c / f"{role}-key.pem")
with open_session(opts, "operator" if role == "operator" else "rogue", timeout_s=10) as s:
    time.sleep(0.5)
    for _ in range(n):
        s.put("teleop/@NAME@/ms/tx", role.encode())
    out = {}
    if role == "operator":
        cc = ClockClient(s, "teleop/@NAME@/clock/slave", timeout_s=2.0)
        ex = [e for e in (cc.exchange() for _ in range(20)) if e]
        rtts = sorted((t4 - t1) - (t3 - t2) for t1, t2, t3, t4 in ex)
        out = {"exchanges": len(ex), "offset_us": cc.estimator.offset_at(time.time()) * 1e6,
               "rtt_min_us": rtts[0] * 1e6 if rtts else None,
               "rtt_med_us": rtts[len(rtts) // 2] * 1e6 if rtts else None}
    time.sleep(0.3)
print(json.dumps(out), flush=True)
""".replace("@NAME@", NAME)


def _load_harness():
    import importlib.util

    spec = importlib.util.spec_from_file_location("netns_harness", DEPLOY / "netns" / "harness.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_netns_router_and_clients(tmp_path: Path) -> None:
    """The same mTLS+ACL deployment across network namespaces: router, op, chan, slave on 10.213.0.0/24."""
    harness = _load_harness()
    reason = harness.unavailable_reason()
    if reason:
        pytest.skip(reason)
    certs = tmp_path / "certs"
    env = dict(os.environ, EXTRA_SANS_router=f"IP:{harness.ROUTER_IP}")
    subprocess.run(["bash", str(DEPLOY / "certs" / "make-certs.sh"), str(certs)], check=True, capture_output=True,
                   env=env)
    mtls = DEPLOY / "zenoh" / "mtls"
    ep = f"tls/{harness.ROUTER_IP}:7447"
    py = sys.executable
    router_code = (
        "import sys; from pathlib import Path; from teleop.shared.runtime.session import SessionOptions, run_router; "
        "c = Path(sys.argv[1]); raise SystemExit(run_router(SessionOptions(config_file=Path(sys.argv[3]), "
        "listen=[sys.argv[2]], tls_ca=c / 'ca.pem', tls_cert=c / 'router.pem', tls_key=c / 'router-key.pem')))"
    )
    with harness.Topology(prefix=f"t{os.getpid() % 100000}") as topo:
        router = topo.popen("router", [py, "-c", router_code, str(certs), ep, str(mtls / "router.json5")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert "teleop router" in router.stdout.readline()
        slave = topo.popen("slave", [py, "-c", NETNS_SLAVE, str(certs), ep, str(mtls / "slave.json5")],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert slave.stdout.readline().strip() == "ready"
        results = {}
        for host, role in (("chan", "viewer"), ("chan", "channel"), ("op", "operator"), ("op", "nocert")):
            cfg = str(mtls / f"{role}.json5") if role != "nocert" else ""
            r = topo.run(host, [py, "-c", NETNS_PUT, str(certs), ep, role, str(N), cfg], timeout=60)
            assert r.returncode == 0, r.stderr
            results[role] = json.loads(r.stdout.strip().splitlines()[-1])
        slave.stdin.write("done\n")
        slave.stdin.flush()
        counts = json.loads(slave.stdout.readline())
        assert slave.wait(10) == 0
        router.terminate()
        assert router.wait(10) == 0
    print(f"\nnetns: slave (10.213.0.4) received {counts} of {N} puts each from viewer/channel (10.213.0.3) "
          f"and operator (10.213.0.2) via router {harness.ROUTER_IP}; clock operator->slave {results['operator']}; "
          f"no-cert client: {results['nocert']['error']}")
    assert counts == {"operator": N}
    assert results["nocert"]["error"] == (f"operator: cannot connect to {ep}: router refused the TLS handshake "
                                          f"(client certificate missing: pass --tls-cert and --tls-key)")
    assert results["operator"]["exchanges"] == 20
    assert abs(results["operator"]["offset_us"]) < 1000
