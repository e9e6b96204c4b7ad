"""The delay manager (shared/core/delay_manager.py) against hand-built delay sequences: one sample per
period Ts = 50 ms, the delay of the sample of state k arriving at tick ceil(((k - 1) Ts + D) / Ts)."""

from __future__ import annotations

import itertools
import math

import pytest
from teleop.shared.core.delay_manager import LOWER, RAISE, DelayManager, DelayManagerConfig, switch_lead

TS = 0.05


def run(delays: list[float], d0: int, cfg: DelayManagerConfig | None = None, accept: bool = True):
    """Feed the delays (one per sample k = 1, 2, ...) in arrival order at their ticks, with the switch
    lead of equal delays both ways (switch_lead(d)); accept every proposal at once. Returns the manager
    and the list of (tick, proposal)."""
    cfg = cfg or DelayManagerConfig(h_min=0.05, h_max=2.0)
    dm = DelayManager(cfg, TS, d0)
    arrive: dict[int, list[float]] = {}
    for k, D in enumerate(delays, start=1):
        arrive.setdefault(math.ceil(((k - 1) * TS + D) / TS - 1e-9), []).append(D)
    out = []
    for n in range(max(arrive) + 1):
        dm.feed(n, arrive.get(n, []), switch_lead(dm.d, 0.01, TS))
        p = dm.propose(n)
        if p is not None:
            out.append((n, p))
            if accept:
                dm.accept(p.d_new)
    return dm, out


def test_d_req_is_the_on_time_condition():
    dm = DelayManager(DelayManagerConfig(margin_s=0.01), TS, 2)
    # D + margin <= (d + 1) Ts
    assert dm.d_req(0.1) == 2 and dm.d_req(0.14) == 2 and dm.d_req(0.141) == 3
    assert dm.d_req(0.0) == 0 and dm.d_req(0.8) == 16


def test_constant_delay_keeps_h():
    _, props = run([0.1] * 800, d0=2)
    assert props == []


def test_step_up_raises_within_a_stated_time():
    """0.1 s -> 0.8 s at sample 200 (t = 10 s): the first 0.8 s sample arrives at 10.75 s; h is raised
    to cover 0.8 s + margin (d_req = 16, +1 headroom) by the third of them: within 3 periods (0.15 s)."""
    delays = [0.1] * 200 + [0.8] * 400
    _dm, props = run(delays, d0=2)
    n_first = math.ceil((200 * TS + 0.8) / TS - 1e-9)  # k = 201, sent at 10 s
    (n, p), *rest = props
    assert p.kind == RAISE and p.d_old == 2 and p.d_new == 17
    assert n - n_first <= 2  # the 3rd sample past h (confirm = 3)
    assert rest == []  # once raised it stays (no lowering: the delay stays high)


def test_single_outlier_does_not_move_h():
    delays = [0.1] * 300
    delays[150] = 1.2
    delays[151] = 0.9  # two samples at most: below confirm = 3
    dm, props = run(delays, d0=2)
    assert props == []
    assert dm.d == 2


def test_slow_decay_down_with_hysteresis():
    """0.8 s -> 0.1 s: h comes down once, to d_req(0.1) = 2, after the histogram forgets the high
    maxima (their weight 0.7^m < 1 - 0.97: m = 10 intervals = 5 s) and the lower target has held for
    down_hold_s (1 s): 6 s after the step, plus up to an interval of alignment; never twice."""
    delays = [0.8] * 200 + [0.1] * 800
    _dm, props = run(delays, d0=17)
    assert len(props) == 1
    n, p = props[0]
    assert p.kind == LOWER and p.d_old == 17 and p.d_new == 2
    t_step = 200 * TS
    assert 6.0 <= n * TS - t_step <= 7.5


def test_clamped_to_h_max_and_h_min():
    cfg = DelayManagerConfig(h_min=0.2, h_max=0.5)
    _, props = run([0.1] * 40 + [1.0] * 200, d0=4, cfg=cfg)
    assert [p.d_new for _, p in props] == [10]
    dm = DelayManager(cfg, TS, 0)
    assert dm.d == 4  # d0 clamped to h_min


def test_ramp_raises_a_few_times_and_covers_it():
    """0.2 s -> 1.5 s over 20 s (400 samples), then flat: raises only while it rises, each ahead of the
    delay (projected by its slope over the switch lead), then, flat, one lowering onto d_req(1.5) = 30."""
    delays = [0.2 + 1.3 * min(1.0, k / 400) for k in range(600)]
    dm, props = run(delays, d0=4)
    rising = [(n, p) for n, p in props if n * TS <= 400 * TS + 1.5 + 1.0]
    assert all(p.kind == RAISE for _, p in rising)
    ds = [p.d_new for _, p in rising]
    assert ds == sorted(ds) and ds[-1] >= 30
    assert 5 <= len(rising) <= 15  # a change per 2-5 periods of rise, not one per sample
    # every raise covers the delays that arrive until the next change (the run's own late count)
    for (n0, p), (n1, _) in itertools.pairwise(rising):
        arriving = [D for k, D in enumerate(delays, start=1) if n0 <= ((k - 1) * TS + D) / TS < n1]
        assert max(arriving) <= (p.d_new + 1) * TS - 0.01 + 1e-9
    assert [(p.kind, p.d_new) for _, p in props[len(rising):]] == [(LOWER, 30)]
    assert dm.d == 30


def test_refuses_bad_parameters_with_what_to_change():
    with pytest.raises(ValueError, match="quantile"):
        DelayManagerConfig(quantile=1.5).validate(TS)
    with pytest.raises(ValueError, match="multiple of Ts"):
        DelayManagerConfig(h_min=0.07).validate(TS)
    with pytest.raises(ValueError, match="h_max"):
        DelayManagerConfig(h_min=0.5, h_max=0.2).validate(TS)


def test_switch_lead_covers_the_back_direction():
    # the message rides the other direction: its playout delay, one period of slack, the margin
    assert switch_lead(2, 0.01, TS) == 4
    assert switch_lead(16, 0.06, TS) == 19
