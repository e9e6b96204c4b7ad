"""Sealed status messages and the start's replay window (issue 23): in a sealed run a `ready` (or the
slave's clock estimate) that was forged without the key, sealed with another key, put on another
role's key or replayed from more than STATUS_WINDOW_S ago is refused and counted; it does not start
the run. The keyless roles' status (channel, monitor) stays plain; unsealed runs read as before."""

from __future__ import annotations

import argparse
import threading
import time
import types
from collections.abc import Iterator

import msgpack
import pytest
from teleop.shared.commands.orchestrate import Status, free_port
from teleop.shared.core.auth import SampleAuth
from teleop.shared.runtime.session import SessionOptions, open_session
from teleop.shared.runtime.status import STATUS_WINDOW_S, StatusReader, pack_status, status_seal

RING = SampleAuth(bytes(range(32)))
OTHER = SampleAuth(bytes(range(1, 33)))


def _sample(name: str, role: str, data: bytes):
    return types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda: data),
                                 key_expr=f"teleop/{name}/status/{role}")


def _forgeries(name: str, role: str, now: float, ring: SampleAuth = RING) -> dict[str, bytes]:
    fields = {"role": role, "state": "ready", "t": now}
    return {
        "unsigned": msgpack.packb(fields),                                           # no key at all
        "bad_mac": pack_status(status_seal(OTHER, name), fields),                    # another key
        "bad_mac ": pack_status(status_seal(ring, "other-session"), fields),         # another session
        "stale_status": pack_status(status_seal(ring, name), fields | {"t": now - STATUS_WINDOW_S - 1}),
        "role_mismatch": pack_status(status_seal(ring, name), fields | {"role": "operator"}),
    }


def test_the_reader_refuses_each_forgery_and_counts_it_by_reason() -> None:
    now = time.time()
    r = StatusReader(RING, "s1", clock=lambda: now)
    for why, data in _forgeries("s1", "slave", now).items():
        assert r.read(_sample("s1", "slave", data)) is None, why
    assert r.counts() == {"unsigned": 1, "bad_mac": 2, "stale_status": 1, "role_mismatch": 1}
    genuine = pack_status(status_seal(RING, "s1"), {"role": "slave", "state": "ready", "t": now - 1.0})
    assert r.read(_sample("s1", "slave", genuine)) == {"role": "slave", "state": "ready", "t": now - 1.0}
    # the keyless roles put plain status (their ACL decides who may); garbage is still counted
    assert r.read(_sample("s1", "channel", msgpack.packb({"role": "channel", "state": "ready"})))["state"] == "ready"
    assert r.read(_sample("s1", "monitor", b"\xc1")) is None and r.counts()["unreadable"] == 1
    plain = StatusReader(None, "s1")  # an unsealed run reads the unsigned one as before
    assert plain.read(_sample("s1", "slave", _forgeries("s1", "slave", now)["unsigned"]))["state"] == "ready"


def test_teleop_runs_status_does_not_take_a_forged_ready() -> None:
    st = Status()
    st.set_auth(RING, "s2")
    now = time.time()
    for data in _forgeries("s2", "slave", now).values():
        st.on_sample(_sample("s2", "slave", data))
    st.on_sample(_sample("s2", "channel", msgpack.packb({"role": "channel", "state": "ready", "t": now})))
    assert not st.ready(["slave", "channel"])  # what _wait_ready polls: the run does not start
    assert sum(st.refused().values()) == 5
    st.on_sample(_sample("s2", "slave", pack_status(status_seal(RING, "s2"), {"role": "slave", "state": "ready",
                                                                               "t": time.time()})))
    assert st.ready(["slave", "channel"])


@pytest.fixture
def router() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(SessionOptions(mode="router", listen=[ep]), "router"):
        yield ep


def _leader(router: str, name: str, key: str, wait_s: float):
    from teleop.shared.runtime.node import Node, add_common_args

    p = argparse.ArgumentParser()
    add_common_args(p, "operator")
    args = p.parse_args(["--scenario", "fast", "--name", name, "--sample-key", key, "--mode", "client",
                         "--connect", router, "--no-rerun", "--lead", "--wait-start", str(wait_s)])
    return Node("operator", args)


def test_a_leading_operator_is_not_started_by_forged_readies_and_is_by_the_genuine_one(router: str, tmp_path) -> None:
    from teleop.shared.core.auth import keygen

    key = keygen(tmp_path / "k")
    ring = SampleAuth.from_file(key)
    node = _leader(router, "forged", str(key), 2.0)
    try:
        with open_session(SessionOptions(mode="client", connect=[router]), "slave") as s:
            k = node.keys.status("slave")
            forged = list(_forgeries("forged", "slave", time.time(), ring).values())
            threading.Timer(0.5, lambda: [s.put(k, b) for b in forged]).start()
            assert node.wait_start(peers=["slave"]) is None  # never started: the wait ends at --wait-start
            assert node.status_reader.counts() == {"unsigned": 1, "bad_mac": 2, "stale_status": 1, "role_mismatch": 1}
            genuine = pack_status(status_seal(ring, "forged"), {"role": "slave", "state": "ready", "t": time.time()})
            threading.Timer(0.3, lambda: s.put(k, genuine)).start()
            node.args.wait_start = 5.0
            st = node.wait_start(peers=["slave"])
            assert st is not None and st.leader == "operator" and st.sealed
    finally:
        node.close()
