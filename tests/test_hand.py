"""The console's virtual coupling (shared/core/hand.py): the force law, its saturation, the grasp and
let-go timing a person is promised, staleness, and the coupled master's stability."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import cont2discrete
from teleop.shared.core.hand import FADING, FREE, HELD, Coupling, CouplingConfig, HandSample, coupled_poles
from teleop.shared.core.models import PlantParams
from teleop.shared.core.scenario import builtin

Ts = 0.05


def _run(c: Coupling, hands, letgo=lambda n: -math.inf, X=None, n0=0, steps=40):
    X = np.zeros(2) if X is None else X
    out = []
    for n in range(n0, n0 + steps):
        out.append(c.tick(n, n * Ts, hands(n), letgo(n), X))
    return out


def test_force_law_and_saturation():
    cfg = CouplingConfig(grasp_s=Ts)  # full grasp after one tick
    c = Coupling(cfg, Ts)
    X = np.array([0.1, 0.2])
    t0 = c.tick(0, 0.0, HandSample(0.2, 0.0, 1, 0.0), -math.inf, X)
    # first tick: v_hand = 0 (no previous sample), level 1
    assert t0.state == HELD and t0.level == 1.0
    assert t0.F_h == pytest.approx(100.0 * (0.2 - 0.1) + 10.0 * (0.0 - 0.2))
    # the hand moved 0.01 m in the page's 50 ms: v_hand 0.2 m/s from the page's send times
    t1 = c.tick(1, Ts, HandSample(0.21, Ts, 2, 50.0), -math.inf, X)
    assert c.v_hand == pytest.approx(0.2)
    assert t1.F_h == pytest.approx(100.0 * (0.21 - 0.1) + 10.0 * (0.2 - 0.2))
    # far from the handle: saturated at F_max, both signs
    far = c.tick(2, 2 * Ts, HandSample(1.5, 2 * Ts, 3, 100.0), -math.inf, np.array([-1.0, 0.0]))
    assert far.F_h == pytest.approx(cfg.F_max)
    back = c.tick(3, 3 * Ts, HandSample(-1.5, 3 * Ts, 4, 150.0), -math.inf, np.array([1.0, 0.0]))
    assert back.F_h == pytest.approx(-cfg.F_max)


def test_the_hand_is_dead_reckoned_to_the_tick():
    """x_hand(n) = x_1 + v_hand (t_n - t_1) up to lead_max_s, v_hand from the page's position times."""
    cfg = CouplingConfig()
    c = Coupling(cfg, Ts)
    X = np.zeros(2)
    c.tick(0, 0.0, HandSample(0.0, 0.0, 1, 1000.0), -math.inf, X)
    a = c.tick(1, 0.05, HandSample(0.01, 0.02, 2, 1020.0), -math.inf, X)  # 0.5 m/s, 30 ms old at the tick
    assert c.v_hand == pytest.approx(0.5) and a.x_hand == pytest.approx(0.01 + 0.5 * 0.03)
    # the page re-sends the same position (its ts unchanged): still the same dead reckoning
    r = c.tick(2, 0.07, HandSample(0.01, 0.066, 3, 1020.0), -math.inf, X)
    assert r.fresh and c.v_hand == pytest.approx(0.5) and r.x_hand == pytest.approx(0.01 + 0.5 * 0.05)
    # no new position for longer than lead_max_s: a hand at rest, where it last was
    b = c.tick(3, 0.5, HandSample(0.01, 0.45, 4, 1020.0), -math.inf, X)
    assert b.x_hand == pytest.approx(0.01) and c.v_hand == 0.0 and b.state == HELD
    # a page clock that jumps (or a forged ts) gives no velocity, never a throw
    for ts in (1020.0, 900.0, 1020.0 + 300.0, math.nan):
        c2 = Coupling(cfg, Ts)
        c2.tick(0, 0.0, HandSample(0.0, 0.0, 1, 1020.0), -math.inf, X)
        c2.tick(1, 0.05, HandSample(0.01, 0.03, 2, ts), -math.inf, X)
        assert c2.v_hand == 0.0
    # the velocity clamp
    c3 = Coupling(cfg, Ts)
    c3.tick(0, 0.0, HandSample(0.0, 0.0, 1, 0.0), -math.inf, X)
    c3.tick(1, 0.05, HandSample(1.0, 0.04, 2, 10.0), -math.inf, X)
    assert c3.v_hand == cfg.v_max


def test_grasp_rises_and_letgo_fades_within_the_stated_times():
    cfg = CouplingConfig()
    c = Coupling(cfg, Ts)
    X = np.array([0.0, 0.0])
    hands = lambda n: HandSample(0.2, n * Ts, n, 0.0)
    grasp = _run(c, hands, X=X, steps=10)
    levels = [g.level for g in grasp]
    assert np.all(np.diff(levels) >= 0) and levels[0] > 0
    assert levels[math.ceil(cfg.grasp_s / Ts) - 1] == pytest.approx(1.0)
    assert grasp[0].F_h == pytest.approx(levels[0] * 20.0)  # 100 N/m x 0.2 m, scaled by the grasp level
    # let go at tick 10: F_h is 0 within fade_s + Ts, monotonically
    letgo = _run(c, lambda n: HandSample(0.2, 9 * Ts, 9, 0.0), letgo=lambda n: 9.5 * Ts, X=X, n0=10, steps=20)
    F = np.array([abs(t.F_h) for t in letgo])
    zero_at = int(np.argmax(F == 0.0))
    assert F[0] > 0 and np.all(np.diff(F) <= 1e-12)
    assert zero_at * Ts <= cfg.fade_s + Ts
    assert letgo[0].state == FADING and letgo[zero_at].state == FREE
    kinds = [e["kind"] for e in c.events]
    assert kinds == ["hand_grasp", "hand_letgo", "hand_free"]
    assert "let go" in c.events[1]["text"]


def test_stale_input_lets_go_and_a_slow_background_tab_does_not():
    cfg = CouplingConfig()
    c = Coupling(cfg, Ts)
    # a background tab: one sample a second keeps the grasp (stale_s = 1.5 s)
    slow = _run(c, lambda n: HandSample(0.1, (n // 20) * 1.0, n // 20, 0.0), steps=100)
    assert all(t.state == HELD for t in slow[3:])
    # input stops at t = 5 s (the last sample): F_h is 0 within stale_s + fade_s + Ts of it
    stop = _run(c, lambda n: HandSample(0.1, 4.0, 4, 0.0), n0=100, steps=60)
    first_free = next(i for i, t in enumerate(stop) if t.state == FREE)
    t_free = (100 + first_free) * Ts
    assert t_free - 4.0 <= cfg.stale_s + cfg.fade_s + Ts
    assert t_free - 4.0 >= cfg.stale_s  # not before the staleness limit
    assert "stale" in c.events[-2]["text"]


def test_no_hand_is_no_force_and_a_regrasp_has_no_jump():
    c = Coupling(CouplingConfig(), Ts)
    free = _run(c, lambda n: None, steps=5)
    assert all(t.F_h == 0.0 and t.state == FREE and math.isnan(t.x_hand) for t in free)
    # a hand that grabs 1 m away from the handle: the force rises over grasp_s, never a step beyond
    # level(1 tick) x F_max
    grab = _run(c, lambda n: HandSample(1.0, n * Ts, n, 0.0), n0=5, steps=5)
    assert abs(grab[0].F_h) <= Ts / c.cfg.grasp_s * c.cfg.F_max + 1e-12


def test_coupled_master_poles_against_scipy():
    """The coupled master's sampled poles: ours (ZOH of (1), state feedback) against scipy's
    cont2discrete of the same model."""
    p = PlantParams().master
    A = np.array([[0.0, 1.0], [-p.K / p.M, -p.B / p.M]])
    B = np.array([[0.0], [1.0 / p.M]])
    Ad, Bd, *_ = cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), Ts, method="zoh")
    ref = np.sort_complex(np.linalg.eigvals(Ad - Bd @ np.array([[100.0, 10.0]])))
    ours = np.sort_complex(coupled_poles(p, Ts, 100.0, 10.0))
    assert np.allclose(ours, ref, atol=1e-12)
    assert np.max(np.abs(ours)) == pytest.approx(0.8407, abs=1e-4)


@pytest.mark.parametrize("name", sorted(builtin()))
def test_the_default_coupling_is_stable_in_every_builtin(name):
    s = builtin()[name]
    assert np.max(np.abs(coupled_poles(s.plant.master, s.Ts, s.console.K_c, s.console.B_c))) < 0.999


def test_bad_config_is_refused_with_what_to_change():
    with pytest.raises(ValueError, match="F_max"):
        CouplingConfig(F_max=0.0).validate()
    with pytest.raises(ValueError, match="rail_min"):
        CouplingConfig(rail_min=1.0, rail_max=-1.0).validate()
    with pytest.raises(ValueError, match="K_c"):
        CouplingConfig(K_c=float("nan")).validate()


def _sway(rate_hz: float, cfg: CouplingConfig | None = None, stamp_jitter_s: float = 0.0, T: float = 20.0,
          seed: int = 0) -> float:
    """RMS |x_s - x_hand| of paper-1 with dgpc-qp, a hand swaying 0.3 m with an 8 s period, sampled by a
    page at rate_hz (+-20 % jitter on the sample times, each stamped up to stamp_jitter_s late) and
    coupled through Coupling(cfg)."""
    from dataclasses import replace

    from teleop.shared.core.scenario import load
    from teleop.shared.core.sim import Loop

    rng = np.random.default_rng(seed)
    sc = replace(load("paper-1"), controller="dgpc-qp", duration=T)
    loop, c = Loop(sc, None), Coupling(cfg or CouplingConfig(), sc.Ts)
    times = np.cumsum(1 / rate_hz * (1 + rng.uniform(-0.2, 0.2, int(T * rate_hz))))
    stamps = times + rng.uniform(0.0, stamp_jitter_s, times.size)
    path = lambda t: 0.3 * math.sin(2 * math.pi * t / 8.0)
    err, j = [], -1
    for n in range(sc.steps):
        t = n * sc.Ts
        while j + 1 < len(times) and stamps[j + 1] + 0.001 <= t:  # 1 ms of transport after the stamp
            j += 1
        hand = HandSample(path(times[j]), stamps[j] + 0.001, j, stamps[j] * 1e3) if j >= 0 else None
        X_s = loop.slave.X
        loop.step(c.tick(n, t, hand, -math.inf, loop.master.X).F_h)
        err.append(X_s[0] - path(t))
    return float(np.sqrt(np.mean(np.square(err[60:]))))


# the newest sample alone: no fit (one position), no dead reckoning
NEWEST = CouplingConfig(fit_s=1e-6, lead_max_s=1e-6)


def test_the_dead_reckoned_hand_tracks_at_a_fast_and_a_slow_page():
    """The reason for the estimator (module docstring): with the newest sample alone the slave's error
    grows with the page's staircase; the fitted, dead-reckoned hand keeps it small at 60 and 25 Hz."""
    fast, slow = _sway(60.0), _sway(25.0)
    assert fast < 0.045 and slow < 0.055
    assert _sway(25.0, NEWEST) > 2 * slow  # 0.120 against 0.045 m


def test_the_fit_rides_out_stamps_that_jitter():
    """A busy page stamps its positions up to 15 ms late: the line through 0.25 s of positions keeps the
    error small where a two-point slope does not."""
    fitted = _sway(30.0, stamp_jitter_s=0.015)
    two_point = _sway(30.0, CouplingConfig(fit_s=1e-6), stamp_jitter_s=0.015)
    assert fitted < 0.09 and two_point > 1.3 * fitted  # 0.068 against 0.107 m
