"""`teleop bench --scaling`: the period sweep's scenarios are the scaled paper tuning (and stable), and
a multi-session run on one router yields one judged summary per session."""

from __future__ import annotations

from pathlib import Path

import pytest
from teleop.shared.commands.bench_scaling import _digest, _scenario_toml, run_sessions
from teleop.shared.core.scenario import builtin, load
from teleop.shared.core.sim import check_stability


@pytest.mark.parametrize(("Ts", "tuning"), [(0.01, (25, 50, 30, 0.25 * 5**6)), (0.001, (250, 500, 300, 3.90625e9))])
def test_period_sweep_scales_the_paper_tuning(tmp_path: Path, Ts: float, tuning: tuple) -> None:
    scen = load(str(_scenario_toml(Ts, 20.0, tmp_path)))
    c = scen.dgpc
    assert (c.Hw, c.Hp, c.Hu) == tuning[:3] and c.R == pytest.approx(tuning[3], rel=1e-12)
    assert c.Ts == Ts and c.d == round(1.0 / Ts) and scen.duration == 20.0
    if Ts == 0.001:  # the same tuning as the built-in 1 kHz scenario
        ref = builtin()["paper-1-1khz"]
        assert (c.Hw, c.Hp, c.Hu, c.R) == (ref.dgpc.Hw, ref.dgpc.Hp, ref.dgpc.Hu, ref.dgpc.R)
        assert scen.supervisor == ref.supervisor
    else:
        check_stability(scen)  # raises UnstableTuning otherwise


def test_two_sessions_on_one_router(tmp_path: Path) -> None:
    res = run_sessions(2, "fast", 3.0, tmp_path)
    assert len(res["sessions"]) == 2 and res["router_cpu_s"] is not None and res["router_cpu_s"] > 0
    for s in res["sessions"]:
        assert s["exit_codes"] == {"operator": 0, "channel": 0, "slave": 0}
        assert all(v is not None and v > 0 for v in s["cpu_s"].values()), s
        assert s["max_abs_diff_vs_sim_m"] is not None and s["max_abs_diff_vs_sim_m"] < 0.05  # load: generous
    d = _digest(res)
    assert d["sessions"] == 2 and d["Ts_ms"] == 50.0
    mean_op = sum(s["cpu_s"]["operator"] for s in res["sessions"]) / 2
    assert d["cpu_us_per_period_mean"]["operator"] == pytest.approx(1e6 * mean_op / 60, abs=0.1)
