import heapq
import math
import threading
import time
import types
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import pytest
from teleop.shared.core.metrics import summary_stats
from teleop.shared.core.playout import (
    ACCEPTED,
    DUPLICATE,
    OUT_OF_WINDOW,
    OUTCOMES,
    REJECTED,
    STALE,
    FirstByK,
    Late,
    Mailbox,
    Stats,
    Taken,
)
from teleop.shared.core.protocol import MasterSample, SlaveSample, encode

TS = 0.05  # sender and consumer step [s]
D = 20  # playout delay in steps
H = D * TS


@dataclass(frozen=True)
class S:
    k: int
    t_send: float


COUNTERS = ("pushed", "accepted", "duplicate", "stale", "out_of_window", "rejected", "future_t_send",
            "old_t_send", "takes", "taken_ok", "late", "lost", "skipped", "discarded", "depth")


def check_identities(mb: Mailbox) -> None:
    st = {key: getattr(mb, key) for key in COUNTERS}  # the attributes stats() reports
    assert st["pushed"] == (st["accepted"] + st["duplicate"] + st["stale"] + st["out_of_window"] + st["rejected"]
                            + st["future_t_send"] + st["old_t_send"])
    assert st["takes"] == st["taken_ok"] + st["late"] + st["lost"]
    assert st["accepted"] == st["taken_ok"] + st["discarded"] + st["depth"]
    assert min(st[k] for k in ("late", "lost", "skipped", "discarded", "depth")) >= 0


# --- the timeline of docs/timing.md ---------------------------------------------------------------

def test_constant_channel_equal_h_nothing_late_and_exact_slack():
    # State k is created 2 ms into tick k-1 (t_send), the channel holds it exactly h, transport adds
    # 0.5 ms; the consumer takes k at tick k + d. Slack = Ts - 2 ms - 0.5 ms, delay = h + 0.5 ms.
    create, transport = 0.002, 0.0005
    mb = Mailbox(start=1)
    n_steps = 400
    for n in range(n_steps):
        t_tick = n * TS
        # arrivals due before this tick (channel exactly h)
        k_arr = n - D + 1
        if k_arr >= 1:
            t_send = (k_arr - 1) * TS + create
            assert mb.push(S(k_arr, t_send), t_send + H + transport) == ACCEPTED
        j = n - D
        if j >= 1:
            got = mb.take(j, t_tick)
            assert isinstance(got, Taken) and got.sample.k == j
            assert got.delay == pytest.approx(H + transport, abs=1e-12)
            assert got.slack == pytest.approx(TS - create - transport, abs=1e-12)
            assert got.t_arrival == pytest.approx((j - 1) * TS + create + H + transport, abs=1e-12)
    st = mb.stats()
    assert st["late"] == st["lost"] == st["skipped"] == 0
    assert st["taken_ok"] == n_steps - D - 1
    assert st["depth"] == 1  # one period ahead: the sample for the next tick is already there
    assert st["slack"]["min"] == pytest.approx(TS - create - transport)
    assert st["slack"]["max"] == pytest.approx(TS - create - transport)
    assert st["delay"]["mean"] == pytest.approx(H + transport)
    check_identities(mb)


def test_arrival_at_the_tick_instant_is_on_time_after_it_is_late():
    mb = Mailbox()
    assert mb.push(S(3, 0.0), 5.0) == ACCEPTED
    got = mb.take(3, 5.0)
    assert got is not None and got.slack == 0.0
    assert mb.take(4, 6.0) is None  # not there at its tick
    assert mb.push(S(4, 1.0), 6.0 + 1e-9) == STALE
    st = mb.stats()
    assert st["late"] == 1 and st["lost"] == 0 and st["taken_ok"] == 1
    (late,) = mb.drain_late()
    assert late.k == 4 and late.slack == pytest.approx(-1e-9) and late.delay == pytest.approx(5.0 + 1e-9)
    check_identities(mb)


def test_late_arrival_moves_lost_to_late_with_exact_numbers():
    mb = Mailbox()
    mb.set_clock_offset(0.25)  # receiver = sender + 0.25 s
    assert mb.take(10, 100.0) is None
    assert mb.take(11, 100.05) is None
    assert mb.stats()["lost"] == 2 and mb.stats()["late"] == 0
    # k = 10 sent at sender time 98.5, arrives at 100.125: delay 100.125 - (98.5 + 0.25) = 1.375,
    # slack = 100.0 - 100.125 = -0.125
    assert mb.push(S(10, 98.5), 100.125) == STALE
    st = mb.stats()
    assert st["lost"] == 1 and st["late"] == 1 and st["stale"] == 1
    assert mb.drain_late() == [Late(10, pytest.approx(1.375), pytest.approx(-0.125))]
    assert mb.drain_late() == []  # drained
    assert mb.last_delay == pytest.approx(1.375)
    assert st["slack"]["min"] == pytest.approx(-0.125) and st["delay"]["n"] == 1
    # a second copy of a late sample is a duplicate: no second lost -> late move, no measurement
    assert mb.push(S(10, 98.5), 100.2) == DUPLICATE
    assert mb.stats()["late"] == 1 and mb.stats()["delay"]["n"] == 1 and mb.drain_late() == []
    check_identities(mb)


def test_delay_uses_the_offset_at_arrival():
    mb = Mailbox()
    mb.push(S(0, 1.0), 3.0)
    mb.set_clock_offset(0.5)
    mb.push(S(1, 1.0), 3.0)
    a, b = mb.take(0, 4.0), mb.take(1, 4.0)
    assert a.delay == pytest.approx(2.0) and b.delay == pytest.approx(1.5)
    assert a.slack == b.slack == pytest.approx(1.0)
    with pytest.raises(ValueError):
        mb.set_clock_offset(math.nan)


# --- duplicates, stale, skipping ------------------------------------------------------------------

def test_duplicates_keep_the_first_copy():
    mb = Mailbox()
    first = S(0, 0.0)
    assert mb.push(first, 0.1) == ACCEPTED
    assert mb.push(S(0, 0.0), 0.2) == DUPLICATE  # waiting
    got = mb.take(0, 1.0)
    assert got.sample is first and got.t_arrival == 0.1
    assert mb.push(S(0, 0.0), 2.0) == DUPLICATE  # taken
    st = mb.stats()
    assert st["duplicate"] == 2 and st["accepted"] == 1 and st["delay"]["n"] == 1
    check_identities(mb)


def test_stale_skipped_and_too_old():
    mb = Mailbox(window=8, start=5)
    assert mb.push(S(4, 0.0), 0.0) == STALE  # below the start: never consumed
    assert mb.push(S(6, 0.0), 0.0) == ACCEPTED
    assert mb.take(5, 1.0) is None
    assert mb.take(8, 1.1) is None  # skips 6 (waiting: discarded) and 7
    st = mb.stats()
    assert st["skipped"] == 2 and st["discarded"] == 1 and st["takes"] == 2 and st["lost"] == 2
    assert mb.push(S(6, 0.0), 1.2) == DUPLICATE  # it was there before the skip
    assert mb.push(S(7, 0.0), 1.2) == STALE  # skipped: stale, not late (it had no tick of its own)
    assert mb.push(S(7, 0.0), 1.3) == DUPLICATE
    assert mb.stats()["late"] == 0 and mb.drain_late() == []
    for k in range(9, 30):
        mb.take(k, 2.0)
    # 5 is out of the ring of the 8 most recent consumed k: stale, unclassified, lost stays lost
    assert mb.push(S(5, 0.0), 3.0) == STALE
    st = mb.stats()
    assert st["late"] == 0 and st["lost"] == 2 + 21
    check_identities(mb)


def test_a_long_skip_stays_bounded():
    mb = Mailbox(window=16)
    mb.push(S(3, 0.0), 0.0)
    assert mb.take(10**12, 1.0) is None
    st = mb.stats()
    assert st["skipped"] == 10**12 and st["discarded"] == 1 and st["depth"] == 0
    assert mb.next_k == 10**12 + 1
    assert mb.push(S(10**12 - 1, 0.0), 2.0) == STALE  # in the ring, skipped
    assert mb.push(S(10**12 - 1, 0.0), 2.0) == DUPLICATE
    check_identities(mb)


def test_take_must_increase():
    mb = Mailbox()
    mb.take(3, 0.0)
    assert mb.last_taken == 3
    with pytest.raises(ValueError, match="must increase"):
        mb.take(3, 0.1)
    with pytest.raises(ValueError):
        mb.take(1, 0.1)
    with pytest.raises(ValueError):
        mb.take(4, math.inf)


# --- window, capacity, flood ----------------------------------------------------------------------

def test_out_of_window_flood_neither_evicts_nor_grows():
    W = 256
    mb = Mailbox(window=W)
    rng = np.random.default_rng(11)
    genuine = list(range(0, W, 3))
    for k in genuine[: len(genuine) // 2]:
        assert mb.push(S(k, 0.0), 0.5) == ACCEPTED
    flood = [W + i for i in range(5000)] + [int(x) for x in rng.integers(W, 2**62, size=5000)]
    assert [mb.push(S(k, 0.0), 0.6) for k in flood] == [OUT_OF_WINDOW] * 10_000
    for k in genuine[len(genuine) // 2:]:
        assert mb.push(S(k, 0.0), 0.7) == ACCEPTED  # nothing of the flood was remembered
    assert mb.depth == len(genuine) <= W and len(mb._box) <= W
    assert mb.stats()["delay"]["n"] == len(genuine)  # refused samples are not measured
    got = [mb.take(k, 1.0) for k in range(W)]
    assert [k for k, g in enumerate(got) if g is not None] == genuine
    # the window moves with the consumer: the same k that was refused is accepted now
    assert mb.push(S(W, 0.0), 1.1) == ACCEPTED
    check_identities(mb)


def test_capacity_rejects_and_does_not_remember():
    mb = Mailbox(window=100, capacity=3)
    assert [mb.push(S(k, 0.0), 0.0) for k in range(4)] == [ACCEPTED] * 3 + [REJECTED]
    assert mb.push(S(3, 0.0), 0.1) == REJECTED
    mb.take(0, 1.0)
    assert mb.push(S(3, 0.0), 1.0) == ACCEPTED  # a retransmission may succeed
    check_identities(mb)


def test_constructor_and_argument_validation():
    for kw in ({"window": 0}, {"capacity": 0}, {"stats_window": 0}):
        with pytest.raises(ValueError):
            Mailbox(**kw)
    mb = Mailbox()
    with pytest.raises(ValueError):
        mb.push(S(0, 0.0), math.nan)
    assert mb.stats()["pushed"] == 0
    assert set(OUTCOMES) == {ACCEPTED, DUPLICATE, STALE, OUT_OF_WINDOW, REJECTED, "future_t_send", "old_t_send"}


def test_works_with_protocol_samples():
    mb: Mailbox[MasterSample] = Mailbox()
    m = MasterSample(seq=0, k=4, t_send=1.0, x_m=0.0, v_m=0.0, F_h=0.0, F_e_felt=0.0)
    assert mb.push(m, 1.05) == ACCEPTED
    got = mb.take(4, 1.1)
    assert got.sample is m and got.delay == pytest.approx(0.05) and got.slack == pytest.approx(0.05)


# --- random interleavings against a plain reference model -----------------------------------------

class Reference:
    """The documented semantics with unbounded memory (except for what the doc says is bounded)."""

    def __init__(self, window: int, capacity: int, start: int, max_future_s: float = math.inf,
                 max_age_s: float = math.inf):
        self.W, self.cap, self.next, self.start = window, capacity, start, start
        self.F, self.A = max_future_s, max_age_s
        self.box: dict[int, tuple[S, float]] = {}
        self.done: dict[int, list] = {}  # k -> [state, t_tick]
        self.c = dict.fromkeys(("pushed", "accepted", "duplicate", "stale", "out_of_window", "rejected",
                                "future_t_send", "old_t_send", "takes", "taken_ok", "late", "lost", "skipped", "discarded"), 0)
        self.delays: list[float] = []
        self.slacks: list[float] = []
        self.late: list[tuple[int, float, float]] = []

    def push(self, s: S, t: float) -> str:
        c = self.c
        c["pushed"] += 1
        k = s.k
        if t - s.t_send < -self.F:  # refused first, whatever k: nothing else changes
            c["future_t_send"] += 1
            return "future_t_send"
        if t - s.t_send > self.A:
            c["old_t_send"] += 1
            return "old_t_send"
        if k >= self.next:
            if k in self.box:
                c["duplicate"] += 1
                return DUPLICATE
            if k - self.next >= self.W:
                c["out_of_window"] += 1
                return OUT_OF_WINDOW
            if len(self.box) >= self.cap:
                c["rejected"] += 1
                return REJECTED
            self.box[k] = (s, t)
            self.delays.append(t - s.t_send)
            c["accepted"] += 1
            return ACCEPTED
        if k >= max(self.start, self.next - self.W):
            state, t_tick = self.done[k]
            if state in ("taken", "late", "skipped_seen"):
                c["duplicate"] += 1
                return DUPLICATE
            if state == "missing":
                self.done[k][0] = "late"
                c["lost"] -= 1
                c["late"] += 1
                self.slacks.append(t_tick - t)
                self.late.append((k, t - s.t_send, t_tick - t))
            else:
                self.done[k][0] = "skipped_seen"
        self.delays.append(t - s.t_send)
        c["stale"] += 1
        return STALE

    def take(self, k: int, t: float) -> tuple | None:
        c = self.c
        for kk in range(self.next, k):
            c["skipped"] += 1
            seen = self.box.pop(kk, None) is not None
            c["discarded"] += seen
            self.done[kk] = ["skipped_seen" if seen else "skipped", t]
        self.next = k + 1
        c["takes"] += 1
        got = self.box.pop(k, None)
        if got is None:
            c["lost"] += 1
            self.done[k] = ["missing", t]
            return None
        c["taken_ok"] += 1
        self.done[k] = ["taken", t]
        self.slacks.append(t - got[1])
        return got[0], got[1], t - got[1]


@pytest.mark.parametrize("seed", range(1, 13))
def test_random_interleavings_match_the_reference_and_keep_the_identities(seed):
    rng = np.random.default_rng(seed)
    W = int(rng.choice([8, 32, 200]))
    cap = int(rng.choice([W, 4]))
    start = int(rng.integers(0, 5))
    mb: Mailbox[S] = Mailbox(window=W, capacity=cap, start=start, stats_window=50, max_future_s=0.2,
                             max_age_s=0.45)
    ref = Reference(W, cap, start, 0.2, 0.45)
    t = 0.0
    k_send = start
    outcomes: set[str] = set()
    for _ in range(4000):
        t += float(rng.exponential(0.01))
        r = rng.random()
        if r < 0.55:  # an arrival: mostly the next few k, some old, some far in the future, copies
            u = rng.random()
            if u < 0.7:
                k = k_send + int(rng.integers(-3, 4))
                k_send += 1
            elif u < 0.85:
                k = ref.next - int(rng.integers(1, 3 * W))
            elif u < 0.95:
                k = ref.next + int(rng.integers(0, 2 * W))
            else:
                k = int(rng.integers(0, 2**40))
            # mostly plausible send times, some beyond the age bound, some in the future (forged)
            s = S(k, t - float(rng.uniform(0.0, 0.5)) if rng.random() > 0.03 else t + float(rng.uniform(0.1, 1.0)))
            out = mb.push(s, t)
            assert out == ref.push(s, t), (k, out)
            outcomes.add(out)
        else:  # a tick: usually the next k, sometimes a skip
            k = ref.next + (int(rng.integers(1, 2 * W)) if rng.random() < 0.05 else 0)
            got, want = mb.take(k, t), ref.take(k, t)
            if want is None:
                assert got is None
            else:
                assert (got.sample, got.t_arrival, got.slack) == want
                k_send = max(k_send, k + 1)
        for key, v in ref.c.items():
            assert getattr(mb, key) == v, key
        check_identities(mb)
    assert outcomes == set(OUTCOMES) if cap < W else outcomes == set(OUTCOMES) - {REJECTED}, (W, cap, outcomes)
    assert ref.c["late"] > 0 and ref.c["lost"] > 0 and ref.c["skipped"] > 0
    assert {key: v for key, v in mb.stats().items() if key in COUNTERS} == {
        key: getattr(mb, key) for key in COUNTERS}
    late = mb.drain_late()
    assert [(x.k, x.delay, x.slack) for x in late] == ref.late[-W:]
    st = mb.stats()
    for name, values in (("delay", ref.delays), ("slack", ref.slacks)):
        x = np.array(values)
        assert st[name]["n"] == x.size and st[name]["window"] == 50
        assert st[name]["min"] == x.min() and st[name]["max"] == x.max()
        assert st[name]["mean"] == pytest.approx(x.mean(), rel=1e-9, abs=1e-12)
        assert st[name]["median"] == pytest.approx(np.median(x[-50:]))
        assert st[name]["p99"] == pytest.approx(np.percentile(x[-50:], 99))


# --- bounded memory -------------------------------------------------------------------------------

def test_a_million_samples_in_flat_memory():
    W, SW = 64, 1000
    mb: Mailbox[S] = Mailbox(window=W, stats_window=SW)
    n, d = 1_000_000, 10
    push, take = mb.push, mb.take
    for i in range(n + d + 1):
        # tick i takes k = i - d; sample k arrives 5 ms after its t_send, except every 1000th,
        # which arrives 2.1 ms after the tick that took it
        if i < n and i % 1000:
            push(S(i, i * 1e-3), i * 1e-3 + 0.005)
        if i > d and (i - d - 1) % 1000 == 0:
            k = i - d - 1
            push(S(k, k * 1e-3), (k + d) * 1e-3 + 0.0021)
        if d <= i < n + d:
            take(i - d, i * 1e-3)
        if i % 250_000 == 0:
            assert len(mb._box) <= W and len(mb._late) <= W
    st = mb.stats()
    assert st["pushed"] == st["taken_ok"] + st["late"] == n and st["late"] == n // 1000
    assert len(mb._box) == 0 and len(mb._late) == W  # nobody drained: the oldest are forgotten
    assert len(mb._ring_k) == len(mb._ring_state) == len(mb._ring_t) == W
    assert mb.delays._ring.size == mb.slacks._ring.size == SW
    assert st["delay"]["n"] == n and st["slack"]["n"] == n
    assert st["delay"]["max"] == pytest.approx(0.0121) and st["slack"]["min"] == pytest.approx(-0.0021)
    check_identities(mb)


def test_stats_streams_exact_extremes_and_a_recent_median():
    s = Stats(window=100)
    assert s.summary()["median"] is None and s.summary()["n"] == 0
    x = np.random.default_rng(3).normal(size=1000)
    for v in x:
        s.add(float(v))
    out = s.summary()
    assert out["n"] == 1000 and out["window"] == 100
    assert out["min"] == x.min() and out["max"] == x.max() and out["mean"] == pytest.approx(x.mean())
    assert out["median"] == pytest.approx(np.median(x[-100:]))
    assert out["p99"] == pytest.approx(np.percentile(x[-100:], 99))
    np.testing.assert_array_equal(s.recent(), x[-100:])
    small = Stats(window=100)
    for v in (3.0, 1.0, 2.0):
        small.add(v)
    assert small.summary() == {**summary_stats([3.0, 1.0, 2.0]), "window": 100}


def test_first_by_k_keeps_the_first_value_of_the_most_recent_steps():
    """FirstByK: in order (with later copies) exactly the capped OrderedDict it replaces; reordered,
    duplicated and with stragglers, per slot k % size the newest k with its first value. Its arrays
    never grow (an OrderedDict rebuilt its table at 21 846, 43 691, 87 382 entries: 1-4 ms each)."""
    ring, ref = FirstByK(64), OrderedDict()
    for k in range(1, 5001):
        for v in (float(k), -1.0):  # a second copy of k later: the first value is kept
            assert ring.put_first(k, v) == (v > 0)
            if k not in ref:
                ref[k] = v
                if len(ref) > 64:
                    ref.popitem(last=False)
    assert ring.items() == list(ref.items()) and len(ring) == 64
    rng = np.random.default_rng(3)
    ks = np.arange(1, 5001) + rng.integers(-3, 4, 5000)  # reordered by up to 3 steps
    ks = np.concatenate([ks, ks[rng.integers(0, ks.size, 500)]])  # late copies, some far behind
    ring, model = FirstByK(64), {}
    size0 = ring._k.nbytes + ring._v.nbytes
    for i, k in enumerate(ks.tolist()):
        fresh = model.get(k % 64, (-1, 0.0))[0] < k
        assert ring.put_first(k, float(i)) == fresh, (i, k)
        if fresh:
            model[k % 64] = (k, float(i))
    assert ring.items() == sorted(model.values())
    assert ring._k.nbytes + ring._v.nbytes == size0
    with pytest.raises(ValueError, match="size must be >= 1"):
        FirstByK(0)


def test_channel_direction_bookkeeping_is_bounded():
    from teleop.channel.emulator import Direction

    d = types.SimpleNamespace(RECENT=100, ERRORS_KEEP=10, errors=[], forward_error=Stats(window=50),
                              applied_by_k=FirstByK(100))
    for k in range(10_000):
        Direction._record(d, k, 1e-4 * (k % 7), 0.25)
        Direction._record(d, k, 0.0, 9.0)  # a duplicate copy: the first applied delay is kept
        assert len(d.errors) <= 20 and len(d.applied_by_k) <= 100
    items = d.applied_by_k.items()
    assert [k for k, _ in items] == list(range(9900, 10_000)) and {v for _, v in items} == {0.25}
    assert d.forward_error.n == 20_000 and d.forward_error.max == pytest.approx(0.6)
    assert d.errors[-2:] == [1e-4 * (9999 % 7), 0.0]


# --- the worker and the summary -------------------------------------------------------------------

class FakeSession:
    def __init__(self) -> None:
        self.cb = None
        self.undeclared = False

    def declare_subscriber(self, key, cb):
        self.cb = cb
        return types.SimpleNamespace(undeclare=lambda: setattr(self, "undeclared", True))


def _zsample(payload: bytes):
    return types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda: payload))


def test_channel_direction_puts_without_holding_its_lock():
    """A put that blocks (congestion control BLOCK) must not stall the subscriber callback, which
    needs the direction's lock for every arrival."""
    from teleop.channel.emulator import Direction

    in_put, done = threading.Event(), threading.Event()
    lock_free: list[bool] = []
    put: list[bytes] = []

    def blocking_put(payload: bytes) -> None:
        in_put.set()
        done.wait(5)
        put.append(payload)

    d = Direction.__new__(Direction)
    d.errors, d.forward_error, d.applied_by_k, d.heap = [], Stats(), FirstByK(100), []
    d.pub = types.SimpleNamespace(put=blocking_put)
    d.tracker = types.SimpleNamespace(close=lambda: None)
    d._start(FakeSession(), "src", "channel:test")
    t0 = time.monotonic()  # channel time is the monotonic clock
    with d.cv:
        heapq.heappush(d.heap, (t0, 1, b"sample-7", 7, t0 - 0.25))
        d.cv.notify()
    assert in_put.wait(5)
    lock_free.append(d.cv.acquire(timeout=1.0))  # what the callback does for the next arrival
    if lock_free[0]:
        d.cv.release()
    done.set()
    d.close()
    assert lock_free == [True] and put == [b"sample-7"]
    ((k, applied),) = d.applied_by_k.items()
    assert k == 7 and applied >= 0.25 and len(d.errors) == 1


def test_playout_worker_type_checks_from_the_first_sample_and_takes_at_its_clock():
    from teleop.shared.runtime.node import PlayoutWorker

    now = [10.0]
    sess = FakeSession()
    w = PlayoutWorker(sess, "k", 1.0, expect=MasterSample, clock=lambda: now[0], Ts=0.05)
    assert w.buf.window == 4096 + 20 and w.buf.next_k == 1
    m = MasterSample(seq=1, k=1, t_send=9.0, x_m=0.5, v_m=0.0, F_h=0.0, F_e_felt=0.0)
    sess.cb(_zsample(encode(SlaveSample(seq=1, k=2, t_send=9.0, x_s=0.0, v_s=0.0, F_e=0.0, u_s=0.0))))
    sess.cb(_zsample(b"\xc1junk"))
    now[0] = 10.01
    sess.cb(_zsample(encode(m)))
    now[0] = 10.04
    got = w.take(1)
    assert got.sample == m and got.delay == pytest.approx(1.01) and got.slack == pytest.approx(0.03)
    assert w.take(2) is None
    now[0] = 10.1
    sess.cb(_zsample(encode(MasterSample(seq=2, k=2, t_send=9.05, x_m=0.0, v_m=0.0, F_h=0.0, F_e_felt=0.0))))
    (late,) = w.drain_late()
    assert late.k == 2 and late.slack == pytest.approx(-0.06)
    st = w.stats()
    assert st["wrong_type"] == 1 and st["rejected_decode"] == 1 and st["rejected_reasons"]
    assert st["playout_delay"] == 1.0 and st["taken_ok"] == 1 and st["late"] == 1 and st["lost"] == 0
    assert (w.buf.depth, w.buf.late, w.buf.lost, w.buf.duplicate) == (0, 1, 0, 0)
    w.close()
    assert sess.undeclared


def test_summary_direction_from_worker_stats():
    from teleop.shared.commands.summary import _direction

    mb = Mailbox(start=1)
    for k in range(1, 11):
        if k != 4:
            mb.push(S(k, k * TS), k * TS + 0.3)
    for k in range(1, 11):
        mb.take(k, k * TS + 0.32)
    rx = {**mb.stats(), "rejected_decode": 2, "rejected_reasons": {"not_msgpack": 2}, "wrong_type": 1,
          "playout_delay": 0.3}
    out = _direction(rx, sent_by_sender=30, d=6, steps_rx=17, channel=None)
    assert out["sent"] == 30 and out["consumed"] == 10 and out["released"] == 9 and out["lost"] == 1 and out["late"] == 0
    assert out["identity_ok"] and out["rejected"] == 3 and out["playout_delay_s"] == 0.3
    assert out["slack_s"]["min"] == pytest.approx(0.02) and out["delay_s"]["median"] == pytest.approx(0.3)
    assert "release_error_s" not in out and "released_at_tick" not in out
