"""ClockEstimator on synthetic exchanges (no network): offset 2.5 s, skew 50 ppm, asymmetric jitter."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from teleop.shared.core.clocksync import ClockEstimator, Exchange

T0 = 1.7e9  # realistic epoch times: checks float precision too
OFFSET = 2.5
SKEW = 50e-6
WARMUP = 8  # exchanges before the bound is checked (it holds before too, but is then wide)


def server_clock(offset: float = OFFSET, skew: float = SKEW) -> Callable[[float], float]:
    return lambda tc: tc + offset + skew * (tc - T0)


def true_offset(srv: Callable[[float], float], tc: float) -> float:
    return srv(tc) - tc


def exchange(srv: Callable[[float], float], t1: float, d_up: float, d_down: float,
             proc: float = 50e-6) -> tuple[float, float, float, float]:
    """Client sends at t1; d_up/d_down are the one-way delays (true time ~ client time here)."""
    t2 = srv(t1 + d_up)
    t3 = t2 + proc
    t4 = t1 + d_up + proc + d_down
    return t1, t2, t3, t4


def jitter(rng: np.random.Generator, kind: str, scale: float) -> float:
    base = 0.2e-3
    if kind == "exp":
        return base + rng.exponential(scale)
    return base + scale * rng.pareto(1.5)  # heavy tail: infinite variance


@pytest.mark.parametrize("kind", ["exp", "pareto"])
@pytest.mark.parametrize("seed", range(4))
def test_error_within_bound_every_step(kind: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    srv = server_clock()
    est = ClockEstimator(window=64)
    worst_ratio = 0.0
    for k in range(300):
        t1 = T0 + k * 1.0 + rng.uniform(0, 0.01)
        # Asymmetric: the return path is 4x noisier than the outgoing one.
        est.add(*exchange(srv, t1, jitter(rng, kind, 0.5e-3), jitter(rng, kind, 2e-3)))
        if k < WARMUP:
            continue
        # Check at the exchange and half a period later (extrapolated, as the processes use it).
        for tq in (t1, t1 + 0.5):
            err = abs(est.offset_at(tq) - true_offset(srv, tq))
            b = est.bound(tq)
            assert err <= b, (k, tq, err, b)
            worst_ratio = max(worst_ratio, err / b)
        lo, hi = est.skew_interval_ppm()
        assert lo <= SKEW * 1e6 <= hi
    assert est.n_exchanges == 300
    # Converged: sub-millisecond bound, offset error a fraction of it.
    assert est.bound() < 1e-3
    assert abs(est.offset_at(t1) - true_offset(srv, t1)) < 0.5e-3
    assert worst_ratio < 1.0


@pytest.mark.parametrize("seed", range(10))
def test_skew_estimate_within_5ppm(seed: int) -> None:
    """Bound stated: window 128 at 1 exchange/s, asymmetric exp jitter 0.5/2 ms -> |skew err| < 5 ppm.

    (Measured max over seeds ~2 ppm; with window 64 the worst case reaches ~6 ppm.)
    """
    rng = np.random.default_rng(100 + seed)
    srv = server_clock()
    est = ClockEstimator(window=128)
    for k in range(200):
        t1 = T0 + k * 1.0
        est.add(*exchange(srv, t1, jitter(rng, "exp", 0.5e-3), jitter(rng, "exp", 2e-3)))
    assert abs(est.skew_ppm() - 50.0) < 5.0, est.snapshot()


def test_zero_offset_on_symmetric_paths() -> None:
    rng = np.random.default_rng(7)
    srv = server_clock(offset=0.0, skew=0.0)
    est = ClockEstimator()
    for k in range(100):
        d = 0.2e-3 + rng.exponential(1e-3)
        est.add(*exchange(srv, T0 + k, d, d))  # same delay both ways
    assert abs(est.offset_at(T0 + 100)) < 1e-6
    assert abs(est.skew_ppm()) < 0.01
    # iid (not identical) delays both ways: unbiased, within the bound
    est = ClockEstimator()
    for k in range(200):
        est.add(*exchange(srv, T0 + k, 0.2e-3 + rng.exponential(1e-3), 0.2e-3 + rng.exponential(1e-3)))
    assert abs(est.offset_at(T0 + 200)) <= est.bound(T0 + 200)
    assert abs(est.offset_at(T0 + 200)) < 0.2e-3


def test_single_exchange_formulas() -> None:
    ex = Exchange(t1=10.0, t2=12.6, t3=12.7, t4=10.4)
    assert ex.offset == pytest.approx(2.45)
    assert ex.rtt == pytest.approx(0.3)
    est = ClockEstimator()
    est.add(10.0, 12.6, 12.7, 10.4)
    assert est.offset_at(10.2) == pytest.approx(2.45)
    assert est.bound(10.2) == pytest.approx(0.15)
    # Skew unknown yet: the bound grows with the prior (500 ppm) when extrapolating.
    assert est.bound(20.2) == pytest.approx(0.15 + 500e-6 * 10.0)


def test_honest_delay_spikes_are_harmless() -> None:
    """One-way spikes of 50-300 ms on 15% of exchanges (queueing bursts) barely move the estimate."""
    rng = np.random.default_rng(3)
    srv = server_clock()
    est = ClockEstimator()
    for k in range(200):
        up, down = jitter(rng, "exp", 0.3e-3), jitter(rng, "exp", 0.3e-3)
        if rng.random() < 0.15:
            if rng.random() < 0.5:
                up += rng.uniform(0.05, 0.3)
            else:
                down += rng.uniform(0.05, 0.3)
        t1 = T0 + k
        est.add(*exchange(srv, t1, up, down))
        if k >= WARMUP:
            assert abs(est.offset_at(t1) - true_offset(srv, t1)) <= est.bound(t1)
    assert abs(est.offset_at(t1) - true_offset(srv, t1)) < 0.3e-3
    assert est.n_rejected == 0


def test_bad_replies_are_rejected() -> None:
    """Isolated dishonest replies (stale / foreign clock, 0.3 s off, tiny RTT) are held aside and dropped."""
    rng = np.random.default_rng(4)
    srv = server_clock()
    est = ClockEstimator()
    bad_at = {20, 41, 42, 77, 130}
    for k in range(160):
        t1 = T0 + k
        t = exchange(srv, t1, jitter(rng, "exp", 0.3e-3), jitter(rng, "exp", 1e-3))
        if k in bad_at:
            t = (t[0], t[1] + 0.3, t[2] + 0.3, t[3])
            assert est.add(*t) is False
        else:
            est.add(*t)
        if k >= WARMUP:
            assert abs(est.offset_at(t1) - true_offset(srv, t1)) <= est.bound(t1)
    assert est.n_rejected == len(bad_at)
    assert est.n_steps == 0
    assert abs(est.offset_at(t1) - true_offset(srv, t1)) < 0.3e-3


def test_server_clock_step_is_followed() -> None:
    rng = np.random.default_rng(5)
    est = ClockEstimator(step_after=3)
    before, after = server_clock(), server_clock(offset=OFFSET + 1.0)
    for k in range(120):
        srv = before if k < 60 else after
        t1 = T0 + k
        accepted = est.add(*exchange(srv, t1, jitter(rng, "exp", 0.3e-3), jitter(rng, "exp", 1e-3)))
        if k in (60, 61):
            assert not accepted  # suspects until the step is confirmed
    assert est.n_steps == 1
    assert abs(est.offset_at(t1) - true_offset(after, t1)) <= est.bound(t1)
    assert abs(est.offset_at(t1) - true_offset(after, t1)) < 1e-3


def test_conversions_and_snapshot() -> None:
    est = ClockEstimator()
    assert not est.ready
    assert est.offset_at(T0) == 0.0 and est.bound() == math.inf
    srv = server_clock()
    for k in range(30):
        est.add(*exchange(srv, T0 + k, 0.3e-3, 0.3e-3))
    tc = T0 + 31.25
    ts = est.to_server_time(tc)
    assert ts == pytest.approx(srv(tc), abs=1e-6)
    assert est.to_client_time(ts) == pytest.approx(tc, abs=1e-7)
    snap = est.snapshot()
    assert set(snap) >= {"offset", "bound", "skew_ppm", "n_exchanges", "rtt_min", "n_window"}
    assert snap["n_exchanges"] == 30 and snap["n_window"] == 30
    assert snap["rtt_min"] == pytest.approx(0.6e-3, abs=1e-6)  # ulp at 1.7e9 s is 2.4e-7


def test_window_slides() -> None:
    est = ClockEstimator(window=16)
    srv = server_clock()
    for k in range(50):
        est.add(*exchange(srv, T0 + k, 0.3e-3, 0.3e-3))
    assert est.snapshot()["n_window"] == 16 and est.n_exchanges == 50


def test_rejects_non_causal_input() -> None:
    est = ClockEstimator()
    with pytest.raises(ValueError):
        est.add(10.0, 5.0, 4.0, 11.0)  # t3 < t2
    with pytest.raises(ValueError):
        est.add(10.0, 5.0, 5.1, 9.0)  # t4 < t1
    with pytest.raises(ValueError):
        est.add(math.nan, 5.0, 5.1, 11.0)


def test_no_skew_from_a_short_span() -> None:
    """A few seconds of noisy offsets give no skew (min_span_s): extrapolation would be worse than none."""
    rng = np.random.default_rng(9)
    srv = server_clock(skew=0.0)
    est = ClockEstimator(min_span_s=10.0)
    for k in range(10):
        est.add(*exchange(srv, T0 + 0.5 * k, jitter(rng, "exp", 0.3e-3), jitter(rng, "exp", 1e-3)))
    assert est.skew_ppm() == 0.0
    for k in range(10, 60):
        est.add(*exchange(srv, T0 + 0.5 * k, jitter(rng, "exp", 0.3e-3), jitter(rng, "exp", 1e-3)))
    assert est.skew_ppm() != 0.0 and abs(est.skew_ppm()) < 30.0
    lo, hi = est.skew_interval_ppm()
    assert lo <= 0.0 <= hi


# ------------------------------------------------------------------------------------- clock steps
def stepped(at: float, size: float, base: Callable[[float], float] = lambda t: t) -> Callable[[float], float]:
    """A clock reading base(t), stepped by `size` from true time `at` on."""
    return lambda t: base(t) + (size if t >= at else 0.0)


def exchange_true(srv: Callable[[float], float], cli: Callable[[float], float], t: float, d_up: float,
                  d_down: float, proc: float = 50e-6) -> tuple[float, float, float, float]:
    """Exchange started at TRUE time t; srv and cli map true time to each clock's reading."""
    t2 = srv(t + d_up)
    return cli(t), t2, t2 + proc, cli(t + d_up + proc + d_down)


def run_steps(srv, cli, n: int, rng: np.random.Generator, est: ClockEstimator, period: float = 0.25,
              t_start: float = T0) -> list[tuple[float, bool]]:
    out = []
    for k in range(n):
        t = t_start + k * period
        out.append((t, est.add(*exchange_true(srv, cli, t, jitter(rng, "exp", 0.3e-3),
                                              jitter(rng, "exp", 1e-3)))))
    return out


@pytest.mark.parametrize("size", [2.5, -2.5])
@pytest.mark.parametrize("which", ["server", "client"])
def test_step_of_either_clock_rebases_within_3_exchanges(size: float, which: str) -> None:
    """A +-2.5 s step of the server clock or of the client's own: re-based on the 3rd exchange after
    it, step size recorded, and the estimate right at once (no mixture of before and after)."""
    rng = np.random.default_rng(11 if which == "server" else 12)
    t_step = T0 + 60 * 0.25 + 0.1  # between exchanges 60 and 61
    srv = stepped(t_step, size, server_clock()) if which == "server" else server_clock()
    cli = stepped(t_step, size) if which == "client" else (lambda t: t)
    est = ClockEstimator()
    run_steps(srv, cli, 61, rng, est)
    assert est.n_steps == 0 and est.drain_events() == []
    after = []
    for k in range(61, 80):
        t = T0 + k * 0.25
        est.add(*exchange_true(srv, cli, t, jitter(rng, "exp", 0.3e-3), jitter(rng, "exp", 1e-3)))
        after.append(est.n_steps)
        tc = cli(t)
        truth = srv(t) - tc
        if est.n_steps:
            assert abs(est.offset_at(tc) - truth) <= est.bound(tc)
            assert abs(est.offset_at(tc) - truth) < 2e-3
        else:
            assert est.pending == len(after)  # suspects held aside, old estimate kept meanwhile
    assert after.index(1) + 1 <= 3, after  # re-based within 3 exchanges after the step
    assert est.steps_detected == 1
    (ev,) = est.drain_events()
    expected = size if which == "server" else -size  # offset is server minus client
    assert ev["kind"] == "clock_step" and ev["step_s"] == pytest.approx(expected, abs=2e-3)
    assert est.last_step is not None and est.last_step["step_s"] == ev["step_s"]
    assert ev["exchanges"] == 3 and est.drain_events() == []
    assert est.snapshot()["n_window"] == 19 - 3 + 3  # only exchanges after the step


@pytest.mark.parametrize("size", [2.5, -2.5])
def test_single_outliers_never_rebase(size: float) -> None:
    """One stale reply 2.5 s off with a tiny round trip, a pair of them, and single replies delayed by
    0.3-2.5 s: no re-base, estimate unharmed."""
    rng = np.random.default_rng(21)
    srv = server_clock()
    est = ClockEstimator(step_after=3)
    bad = {30: "stale", 50: "stale", 51: "stale", 70: "delayed", 90: "delayed_up", 110: "stale"}
    for k in range(140):
        t = T0 + k * 0.25
        t1, t2, t3, t4 = exchange_true(srv, lambda x: x, t, jitter(rng, "exp", 0.3e-3), jitter(rng, "exp", 1e-3))
        if bad.get(k) == "stale":
            t2, t3 = t2 + size, t3 + size
        elif bad.get(k) == "delayed":
            t4 += abs(size)  # the reply sat 2.5 s in a queue
        elif bad.get(k) == "delayed_up":
            t2, t3, t4 = t2 + 0.3, t3 + 0.3, t4 + 0.3
        est.add(t1, t2, t3, t4)
        assert abs(est.offset_at(t) - (srv(t) - t)) <= est.bound(t)
    assert est.n_steps == 0 and est.drain_events() == [] and est.last_step is None
    assert est.n_rejected == 4  # the stale ones; the delayed ones were consistent (wide intervals)
    assert abs(est.offset_at(t) - (srv(t) - t)) < 0.3e-3


def test_skew_survives_a_step() -> None:
    """50 ppm skew fitted before a client step is kept across the re-base (a step changes the offset,
    not the rates) and the refitted skew is right again afterwards."""
    rng = np.random.default_rng(31)
    srv = server_clock()
    t_step = T0 + 120 + 0.3
    cli = stepped(t_step, 2.5)
    est = ClockEstimator(window=128)
    for k in range(120):
        t = T0 + k * 1.0
        est.add(*exchange_true(srv, cli, t, jitter(rng, "exp", 0.5e-3), jitter(rng, "exp", 2e-3)))
    assert abs(est.skew_ppm() - 50.0) < 5.0
    for k in range(120, 124):
        t = T0 + k * 1.0
        est.add(*exchange_true(srv, cli, t, jitter(rng, "exp", 0.5e-3), jitter(rng, "exp", 2e-3)))
    assert est.n_steps == 1
    assert abs(est.skew_ppm() - 50.0) < 5.0  # the prior from before the step, window too short to fit
    tq = T0 + 144  # extrapolated 20 s ahead with the carried skew: still within the stated bound
    assert abs(est.offset_at(cli(tq)) - (srv(tq) - cli(tq))) <= est.bound(cli(tq))
    for k in range(124, 320):
        t = T0 + k * 1.0
        est.add(*exchange_true(srv, cli, t, jitter(rng, "exp", 0.5e-3), jitter(rng, "exp", 2e-3)))
    assert est.n_steps == 1
    assert abs(est.skew_ppm() - 50.0) < 5.0, est.snapshot()
    lo, hi = est.skew_interval_ppm()
    assert lo <= 50.0 <= hi


def test_two_steps_in_a_row_and_back() -> None:
    """+2.5 s then back -2.5 s 5 s later: two re-bases, each within 3 exchanges, sizes recorded."""
    rng = np.random.default_rng(41)
    srv = server_clock()

    def cli(t: float) -> float:
        return t + (2.5 if T0 + 20.1 <= t < T0 + 25.1 else 0.0)

    est = ClockEstimator()
    run_steps(srv, cli, 160, rng, est)
    sizes = [e["step_s"] for e in est.drain_events()]
    assert sizes == [pytest.approx(-2.5, abs=2e-3), pytest.approx(2.5, abs=2e-3)]
    t = T0 + 159 * 0.25
    assert abs(est.offset_at(cli(t)) - (srv(t) - cli(t))) < 1e-3


def test_client_step_during_an_exchange() -> None:
    """The client clock steps +2.5 s between t1 and t4: that exchange's round trip looks 2.5 s long,
    so its interval is wide and consistent with both sides; it is accepted (harmlessly, weight ~0),
    and the three exchanges after it re-base. (A -2.5 s step there gives t4 < t1: ClockClient drops it.)"""
    rng = np.random.default_rng(51)
    srv = server_clock()
    t_step = T0 + 40 * 0.25 + 0.0002  # inside exchange 40
    cli = stepped(t_step, 2.5)
    est = ClockEstimator()
    res = run_steps(srv, cli, 41, rng, est)
    assert res[-1][1] is True and est.n_steps == 0
    run_steps(srv, cli, 3, rng, est, t_start=T0 + 41 * 0.25)
    assert est.n_steps == 1
    t = T0 + 43 * 0.25
    assert abs(est.offset_at(cli(t)) - (srv(t) - cli(t))) < 2e-3
