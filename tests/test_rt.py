"""Real-time loop timing with a simulated clock: absolute deadlines, no drift, missed deadlines."""

from teleop.shared.rt import PeriodStats, Ticker


class FakeClock:
    def __init__(self, t0: float = 100.0):
        self.t = t0
        self.overshoot = 0.0002  # every sleep wakes a little late

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += max(dt, 0.0) + self.overshoot


def test_deadlines_are_absolute_no_drift():
    clk = FakeClock()
    tick = Ticker(epoch=100.0, Ts=0.05, clock=clk, sleep=clk.sleep)
    starts = []
    for n in range(1000):
        starts.append(tick.wait(n))
        clk.t += 0.003  # the work of a tick
        tick.done()
    # tick n starts within the overshoot of epoch + n Ts, even after 1000 periods
    for n, t in enumerate(starts):
        assert 0.0 <= t - (100.0 + n * 0.05) < 0.001
    s = tick.stats.summary()
    assert s["ticks"] == 1000 and s["missed_deadlines"] == 0
    assert s["period_error_ms"]["max"] < 1.0


def test_an_overrun_is_a_missed_deadline_and_the_loop_catches_up():
    clk = FakeClock()
    tick = Ticker(epoch=100.0, Ts=0.05, clock=clk, sleep=clk.sleep)
    for n in range(10):
        tick.wait(n)
        clk.t += 0.12 if n == 3 else 0.001  # tick 3 overruns by more than two periods
        tick.done()
    # tick 3 ends after tick 4 is due, and tick 4, started late, ends after tick 5 is due
    assert tick.stats.missed == 2
    # ticks 4 and 5 were already due: they start at once (late), tick 6 is on time again
    errs = tick.stats.errors
    assert errs[4] > 0.02 and errs[5] > 0.0 and errs[6] < 0.001


def test_period_stats_pure():
    p = PeriodStats(0.05)
    p.record(due=1.0, start=1.001, end=1.01)
    p.record(due=1.05, start=1.05, end=1.2)
    assert p.missed == 1 and p.ticks == 2
    assert abs(p.summary()["period_error_ms"]["max"] - 1.0) < 1e-9
