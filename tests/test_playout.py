import math
from dataclasses import dataclass

import numpy as np
import pytest
from teleop.shared.playout import (
    ACCEPTED,
    DUPLICATE,
    LATE,
    REJECTED,
    STALE,
    PlayoutBuffer,
    summary_stats,
)
from teleop.shared.protocol import MasterSample

TS = 0.05  # sender and consumer step [s]
H = 1.0
GUARD = 0.005


@dataclass(frozen=True)
class S:
    k: int
    t_send: float


def sample(k: int, offset_sender: float = 0.0) -> S:
    return S(k, k * TS + offset_sender)


def lag_steps(h: float = H, guard: float = GUARD) -> int:
    # Consumer takes k at tick k + D, the first tick at or after t_rel.
    return math.ceil((h + guard) / TS - 1e-9)


def run(buf: PlayoutBuffer, arrivals: list[tuple[float, S]], n: int, tick0: float = 0.0,
        lag: int | None = None) -> tuple[dict[int, object], list[str]]:
    """Event simulation: arrivals at their times, consumer ticks at tick0 + j*TS taking j - lag,
    for k in [0, n).

    An arrival at exactly a tick instant is processed before the tick.
    """
    lag = lag_steps() if lag is None else lag
    events = [(t, 0, i) for i, (t, _) in enumerate(arrivals)]
    events += [(tick0 + j * TS, 1, j) for j in range(n + lag + 1)]
    events.sort()
    got: dict[int, object] = {}
    outcomes: list[str] = []
    for t, kind, i in events:
        if kind == 0:
            outcomes.append(buf.push(arrivals[i][1], t))
        else:
            buf.release_due(t)
            k = i - lag
            if 0 <= k < n:
                got[k] = buf.take(k)
    return got, outcomes


def check_identities(buf: PlayoutBuffer) -> None:
    st = buf.stats()
    assert st["pushed"] == st["accepted"] + st["duplicate"] + st["dropped_late"] + st["stale"] + st["rejected"]
    assert st["takes"] == st["taken_ok"] + st["late"] + st["lost"] + st["early"]
    assert min(st["late"], st["lost"], st["early"], st["skipped"]) >= 0


def test_constant_delay_equal_h_nothing_late():
    buf = PlayoutBuffer(H, GUARD)
    n = 400
    arrivals = [(k * TS + H, sample(k)) for k in range(n)]
    got, outcomes = run(buf, arrivals, n)
    assert set(outcomes) == {ACCEPTED}
    assert all(got[k] == sample(k) for k in range(n))
    st = buf.stats()
    assert st["late"] == st["dropped_late"] == st["lost"] == st["early"] == 0
    assert st["taken_ok"] == n
    assert st["delay"]["min"] == pytest.approx(H) and st["delay"]["max"] == pytest.approx(H)
    # Ticks fall on the step grid, t_rel = tick - TS + H + GUARD: error is lag*TS - H - GUARD.
    assert st["release_error"]["max"] == pytest.approx(lag_steps() * TS - H - GUARD)
    check_identities(buf)


def test_arrival_exactly_at_release_instant_is_on_time():
    buf = PlayoutBuffer(H, GUARD)
    s = sample(3)
    t_rel = buf.release_time(s.t_send)
    assert buf.push(s, t_rel) == ACCEPTED
    assert buf.push(sample(4), buf.release_time(sample(4).t_send) + 1e-9) == LATE


def test_jitter_beyond_h_plus_guard_gives_exact_late_count():
    rng = np.random.default_rng(7)
    n = 2000
    delays = H - 0.03 + rng.uniform(0.0, 0.06, size=n)  # spans h +/- 30 ms, guard 5 ms
    expected_late = int(np.sum(delays > H + GUARD))
    assert 0 < expected_late < n
    buf = PlayoutBuffer(H, GUARD)
    arrivals = [(k * TS + d, sample(k)) for k, d in enumerate(delays)]
    got, outcomes = run(buf, arrivals, n)
    assert outcomes.count(LATE) == expected_late
    st = buf.stats()
    assert st["dropped_late"] == st["late"] == expected_late
    assert st["taken_ok"] == n - expected_late and st["lost"] == 0
    assert sum(v is None for v in got.values()) == expected_late
    assert st["delay"]["max"] == pytest.approx(float(delays.max()))
    check_identities(buf)


def test_duplicates_are_counted_apart():
    buf = PlayoutBuffer(H, GUARD)
    s = sample(0)
    assert buf.push(s, 0.1) == ACCEPTED
    assert buf.push(s, 0.2) == DUPLICATE  # buffered
    buf.release_due(H + GUARD)
    assert buf.push(s, 0.3) == DUPLICATE  # released, not taken
    assert buf.take(0) == s
    assert buf.push(s, 2.0) == DUPLICATE  # taken
    late = sample(1)
    assert buf.push(late, 5.0) == LATE
    assert buf.push(late, 5.1) == DUPLICATE  # a late copy was seen
    st = buf.stats()
    assert st["duplicate"] == 4 and st["accepted"] == 1 and st["dropped_late"] == 1
    assert len(buf.delays) == 2  # duplicates do not add delay measurements
    check_identities(buf)


def test_reordering_within_window_is_undone():
    buf = PlayoutBuffer(H, GUARD)
    n = 20
    # All arrive in reverse order, well before their release instants.
    for k in reversed(range(n)):
        assert buf.push(sample(k), 0.5 + (n - k) * 1e-3) == ACCEPTED
    assert buf.depth == n
    rel = buf.release_due(100.0)
    assert [r.k for r in rel] == list(range(n))
    assert all(r.release_error == pytest.approx(100.0 - r.t_rel) for r in rel)
    assert [buf.take(k) for k in range(n)] == [sample(k) for k in range(n)]
    check_identities(buf)


def test_release_order_follows_t_rel_not_arrival():
    buf = PlayoutBuffer(H, GUARD)
    buf.push(sample(5), 0.9)
    buf.release_due(5 * TS + H + GUARD)  # k=5 is released
    # An earlier k arriving before its own t_rel is still released (it was on time).
    assert buf.push(sample(4), 4 * TS + H) == ACCEPTED
    assert buf.next_release_time() == pytest.approx(4 * TS + H + GUARD)
    rel = buf.release_due(10.0)
    assert [r.k for r in rel] == [4]
    assert buf.take(4) == sample(4) and buf.take(5) == sample(5)


def test_next_release_time_and_partial_release():
    buf = PlayoutBuffer(H, GUARD)
    assert buf.next_release_time() is None
    for k in range(3):
        buf.push(sample(k), 0.2)
    assert buf.next_release_time() == pytest.approx(H + GUARD)
    rel = buf.release_due(TS + H + GUARD)
    assert [r.k for r in rel] == [0, 1] and buf.depth == 1 and buf.ready == 2
    assert rel[0].release_error == pytest.approx(TS) and rel[1].release_error == pytest.approx(0.0)
    assert buf.next_release_time() == pytest.approx(2 * TS + H + GUARD)
    assert buf.release_due(0.0) == []


def test_loss_and_late_arrival_after_take():
    buf = PlayoutBuffer(H, GUARD)
    n = 100
    lost = {10, 11, 50}
    arrivals = [(k * TS + H, sample(k)) for k in range(n) if k not in lost]
    got, _ = run(buf, arrivals, n)
    st = buf.stats()
    assert st["lost"] == 3 and st["late"] == 0 and st["taken_ok"] == n - 3
    assert all(got[k] is None for k in lost)
    # A "lost" sample turns up much later: stale, and it moves from lost to late.
    assert buf.push(sample(50), 1000.0) == STALE
    st = buf.stats()
    assert st["lost"] == 2 and st["late"] == 1 and st["stale"] == 1
    assert buf.push(sample(50), 1000.1) == DUPLICATE
    check_identities(buf)


def test_stale_for_skipped_k_is_not_late():
    buf = PlayoutBuffer(H, GUARD)
    for k in range(5):
        buf.push(sample(k), 0.1)
    buf.release_due(10.0)
    assert buf.take(0) == sample(0)
    assert buf.take(3) == sample(3)  # consumer skipped 1 and 2
    st = buf.stats()
    assert st["skipped"] == 2 and st["takes"] == 2 and st["taken_ok"] == 2
    assert buf.push(S(2, 0.0), 10.0) == DUPLICATE  # seen before being skipped
    assert buf.push(S(1, 0.0), 10.0) == DUPLICATE
    buf2 = PlayoutBuffer(H, GUARD)
    buf2.take(7)
    assert buf2.push(sample(5), 0.0) == STALE
    assert buf2.stats()["late"] == 0 and buf2.stats()["lost"] == 1
    check_identities(buf)
    check_identities(buf2)


def test_forced_take_returns_an_early_sample():
    buf = PlayoutBuffer(H, GUARD)
    s0 = sample(0)
    buf.push(s0, 0.1)
    assert buf.take(0, force=True) is s0  # arrived in time, release instant not reached: kept
    st = buf.stats()
    assert st["early"] == 1 and st["taken_ok"] == 0 and st["depth"] == 0 and st["lost"] == 0
    assert buf.take(1, force=True) is None and buf.stats()["lost"] == 1
    assert buf.release_due(10.0) == []  # the forced one is not released a second time
    check_identities(buf)


def test_take_before_release_is_early():
    buf = PlayoutBuffer(H, GUARD)
    buf.push(sample(0), 0.1)
    assert buf.take(0) is None  # consumer forgot release_due / ticks before t_rel
    st = buf.stats()
    assert st["early"] == 1 and st["depth"] == 0
    assert buf.push(sample(0), 0.2) == DUPLICATE
    check_identities(buf)


def test_late_dropped_before_take_counts_late_on_take():
    buf = PlayoutBuffer(H, GUARD)
    assert buf.push(sample(0), 2.0) == LATE
    assert buf.stats()["late"] == 0  # not consumed yet
    assert buf.take(0) is None
    st = buf.stats()
    assert st["late"] == 1 and st["lost"] == 0 and st["dropped_late"] == 1


def test_take_must_increase():
    buf = PlayoutBuffer(H, GUARD)
    buf.take(3)
    with pytest.raises(ValueError, match="must increase"):
        buf.take(3)
    with pytest.raises(ValueError):
        buf.take(1)


def test_clock_offset_shifts_release_instants():
    offset = 2.5  # receiver clock = sender clock + 2.5 s
    buf = PlayoutBuffer(H, GUARD)
    buf.set_clock_offset(offset)
    n = 200
    arrivals = [(k * TS + offset + H, sample(k)) for k in range(n)]
    got, outcomes = run(buf, arrivals, n, tick0=offset)
    assert set(outcomes) == {ACCEPTED}
    assert all(got[k] == sample(k) for k in range(n))
    st = buf.stats()
    assert st["delay"]["median"] == pytest.approx(H)  # offset removed from the measurement
    # Without the offset the same arrivals look 2.5 s late.
    buf0 = PlayoutBuffer(H, GUARD)
    assert buf0.push(sample(0), offset + H) == LATE
    assert buf0.last_delay == pytest.approx(offset + H)


def test_offset_update_applies_to_buffered_samples():
    buf = PlayoutBuffer(H, GUARD)
    buf.push(sample(0), 0.0)
    buf.push(sample(1), 0.0)
    assert buf.next_release_time() == pytest.approx(H + GUARD)
    buf.set_clock_offset(0.3)
    assert buf.next_release_time() == pytest.approx(0.3 + H + GUARD)
    assert buf.release_due(H + GUARD + 0.29) == []
    assert [r.k for r in buf.release_due(0.3 + H + GUARD + TS)] == [0, 1]
    with pytest.raises(ValueError):
        buf.set_clock_offset(math.nan)


def test_capacity_rejects_and_does_not_remember():
    buf = PlayoutBuffer(H, GUARD, capacity=3)
    assert [buf.push(sample(k), 0.0) for k in range(4)] == [ACCEPTED] * 3 + [REJECTED]
    buf.release_due(H + GUARD)  # releasing does not free space, taking does
    assert buf.push(sample(3), 0.0) == REJECTED
    buf.take(0)
    assert buf.push(sample(3), 0.0) == ACCEPTED  # a retransmission may succeed
    check_identities(buf)


def test_works_with_protocol_samples():
    buf: PlayoutBuffer[MasterSample] = PlayoutBuffer(0.1, 0.0)
    m = MasterSample(seq=0, k=4, t_send=1.0, x_m=0.0, v_m=0.0, F_h=0.0, F_e_felt=0.0)
    assert buf.push(m, 1.05) == ACCEPTED
    (r,) = buf.release_due(1.1)
    assert r.sample is m and buf.take(4) is m


def test_counter_identities_random_timeline():
    rng = np.random.default_rng(2024)
    n = 3000
    arrivals = []
    for k in range(n):
        if rng.random() < 0.05:
            continue  # lost
        d = H + rng.normal(0.0, 0.02)
        if rng.random() < 0.01:
            d += rng.uniform(1.0, 5.0)  # very late: arrives after its take (stale)
        arrivals.append((k * TS + d, sample(k)))
        if rng.random() < 0.03:
            arrivals.append((k * TS + d + rng.uniform(0, 0.2), sample(k)))  # duplicate
    buf = PlayoutBuffer(H, GUARD)
    # Ticks come up to 48 ms ahead of the grid; t_rel is 45 ms before the grid tick, so a few
    # takes come before the release instant ("early"). Ticks stay in order.
    events = [(t, 0, s) for t, s in arrivals]
    events += [(j * TS - rng.uniform(0, 0.048), 1, j) for j in range(n + 200)]
    events.sort(key=lambda e: (e[0], e[1]))
    lag = lag_steps()
    for t, kind, x in events:
        if kind == 0:
            buf.push(x, t)
        else:
            buf.release_due(t)
            if x - lag >= 0 and (x - lag) % 97 != 0:  # the consumer skips a few steps
                buf.take(x - lag)
            check_identities(buf)
    st = buf.stats()
    assert st["takes"] == len([j for j in range(n + 200 - lag) if j % 97 != 0])
    for key in ("taken_ok", "late", "lost", "early", "duplicate", "dropped_late", "stale", "skipped"):
        assert st[key] > 0, key
    assert st["depth"] == 0


def test_constructor_validation():
    with pytest.raises(ValueError):
        PlayoutBuffer(-1.0)
    with pytest.raises(ValueError):
        PlayoutBuffer(1.0, guard=math.inf)
    with pytest.raises(ValueError):
        PlayoutBuffer(1.0, capacity=0)
    buf = PlayoutBuffer(1.0)
    with pytest.raises(ValueError):
        buf.push(sample(0), math.nan)
    assert buf.playout_delay == pytest.approx(1.005)


def test_summary_stats():
    assert summary_stats([]) == {"n": 0, "mean": None, "min": None, "median": None, "p99": None, "max": None}
    st = summary_stats(range(101))
    assert st == {"n": 101, "mean": 50.0, "min": 0.0, "median": 50.0, "p99": 99.0, "max": 100.0}
    assert all(isinstance(v, float) for k, v in st.items() if k != "n")
    assert summary_stats(x for x in [2.0])["p99"] == 2.0
