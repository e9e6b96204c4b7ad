"""Exact copies refused before decoding (issue 23): a receiver remembers the bytes of its most recent
payloads with what it learnt from them, so a flood of copies of one genuine sample (or of one forgery)
costs a dict lookup, not a decode and a MAC, and is counted exactly as before (duplicate, or the same
refusal reason); the mailbox's counter identities still hold."""

from __future__ import annotations

import types

import pytest
from teleop.shared.core.auth import SampleAuth
from teleop.shared.core.playout import DUPLICATE, Mailbox, RecentCopies
from teleop.shared.core.protocol import MasterSample, encode


class FakeSession:
    def __init__(self) -> None:
        self.cb = None

    def declare_subscriber(self, key, cb):
        self.cb = cb
        return types.SimpleNamespace(undeclare=lambda: None)


def _z(payload: bytes):
    return types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda: payload))


def test_recent_copies_is_a_bounded_ring() -> None:
    r = RecentCopies(3)
    for i in range(10):
        r.put(bytes([i]), (i, 0.0))
        assert len(r) <= 3
    assert r.get(bytes([9])) == (9, 0.0) and r.get(bytes([6])) is None and r.hits == 1
    with pytest.raises(ValueError, match="size must be >= 1"):
        RecentCopies(0)


def test_push_copy_counts_what_push_would_count() -> None:
    mb = Mailbox(window=8, start=1, ahead=8, max_age_s=1.0)
    m = MasterSample(seq=1, k=2, t_send=10.0, x_m=0.0, v_m=0.0, F_h=0.0, F_e_felt=0.0)
    assert mb.push(m, 10.1) == "accepted"
    assert mb.push_copy(2, 10.0, 10.2) == DUPLICATE  # waiting in the box
    assert mb.push_copy(2, 10.0, 11.5) is None  # too old now: push() says old_t_send, let it
    assert mb.push_copy(5, 10.0, 10.2) is None  # never accepted
    mb.take(1, 10.2)
    mb.take(2, 10.3)
    assert mb.push_copy(2, 10.0, 10.4) == DUPLICATE  # taken
    assert mb.push(m, 10.4) == DUPLICATE  # what push itself says
    assert mb.pushed == mb.accepted + mb.duplicate + mb.stale + mb.out_of_window + mb.rejected \
        + mb.future_t_send + mb.old_t_send


def test_a_flood_of_exact_copies_is_refused_before_decoding(monkeypatch) -> None:
    import time

    from teleop.shared.runtime.node import PlayoutWorker

    ring = SampleAuth(bytes(range(32)))
    seal = ring.bind("copies", bytes(16), "ms")
    other = SampleAuth(bytes(range(1, 33))).bind("copies", bytes(16), "ms")
    now = [100.0]
    sess = FakeSession()
    w = PlayoutWorker(sess, "k", 0.25, expect=MasterSample, clock=lambda: now[0], Ts=0.05, auth=ring)
    w.bind(seal)
    opened = []
    real_open = seal.open
    monkeypatch.setattr(w.decoder, "auth", types.SimpleNamespace(open=lambda d: opened.append(1) or real_open(d)))
    genuine = seal.seal(encode(MasterSample(seq=1, k=1, t_send=99.99, x_m=0.1, v_m=0.0, F_h=0.0, F_e_felt=0.0)))
    forged = other.seal(encode(MasterSample(seq=2, k=2, t_send=99.99, x_m=9.0, v_m=0.0, F_h=0.0, F_e_felt=0.0)))
    t0 = time.perf_counter()
    for _ in range(1000):
        sess.cb(_z(genuine))
        sess.cb(_z(forged))
    dt = time.perf_counter() - t0
    assert len(opened) == 2  # one MAC each: every later copy was known by its bytes
    s = w.stats()
    assert s["accepted"] == 1 and s["duplicate"] == 999 and s["rejected_reasons"] == {"bad_mac": 1000}
    assert s["copies_dropped_early"] == 1998
    assert s["pushed"] == s["accepted"] + s["duplicate"]  # the forged copies never reach the mailbox
    got = w.take(1)
    assert got is not None and got.sample.x_m == 0.1
    print(f"\n2000 copies in {dt * 1e3:.1f} ms ({dt / 2000 * 1e6:.2f} us each)")
