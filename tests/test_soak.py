"""The fast soak (issue 23): `teleop run --scenario paper-1` for 2 minutes with 10 % loss each way and
a 3 s outage of both directions every 40 s, sampled every 5 s from outside (shared/commands/bench_soak.py,
what `teleop bench --soak` runs for an hour). After the first minute no process's memory moves by more
than 10 MB, no process gains threads or open files, the monitor's recording grows less than 1 MB a
minute (2 Hz after the first minute), the clock bound stays sub-millisecond, and the results are complete and readable. `pytest -s` prints the slopes."""

from __future__ import annotations

from pathlib import Path

from teleop.shared.commands.bench_soak import soak_case


def test_a_fast_soak_is_flat_after_its_first_minute(tmp_path: Path) -> None:
    r = soak_case(tmp_path / "soak", "paper-1", 2.0, loss=0.1, outage_every_s=40.0, outage_s=3.0, sample_s=5.0)
    print(f"\nexit {r['exit']}, {r['samples']} samples in {r['wall_s']:.0f} s; teleop run while summarising "
          f"{r['run_rss_mb_while_summarising']} MB; results {r['results']}")
    for p, d in r["procs"].items():
        print(f"  {p:9s} " + ", ".join(f"{f} {v['first']:.1f} -> {v['last']:.1f} (slope {v.get('slope_per_min', 0):+.2f}/min, "
                                        f"range after 1 min {v.get('range_after_settle', 0):.1f})"
                                        for f, v in d.items() if v))
    for n, v in r["files_mb"].items():
        print(f"  {n:20s} {v['last']:.3f} MB, {v.get('slope_per_min', 0):+.3f} MB/min" if v else f"  {n}: -")
    assert r["exit"] == 0
    assert set(r["procs"]) == {"run", "monitor", "operator", "channel", "slave"}
    for p, d in r["procs"].items():
        assert d["rss_mb"]["range_after_settle"] <= 10.0, (p, d["rss_mb"])
        for f in ("threads", "open_files"):
            assert d[f]["growth_after_settle"] <= 2, (p, f, d[f])  # none gained: fewer is fine (children ending)
    res = r["results"]
    assert res["summary"]["partial"] is False and res["summary"]["missing"] == [] and res["unreadable"] == []
    assert res["recordings"] == ["recording.rrd"]
    # the recording after the first minute: at most 2 Hz, sent every 30 s (was 5.4 MB a minute at full rate)
    assert r["files_mb"]["monitor.rrd"]["slope_per_min"] < 1.0, r["files_mb"]["monitor.rrd"]
    assert r["clock_bound_s"]["max"] < 1e-3


def test_long_runs_decimate_the_recording_and_check_the_trace_in_a_fixed_array() -> None:
    import numpy as np
    from teleop.shared.core.scenario import load
    from teleop.shared.views.monitor import _vs_sim
    from teleop.shared.views.rerun_log import Columns

    c = Columns()
    for k in range(30):
        c.add("/a", k, float(k))
    c.decimate(from_k=10, every=5)
    assert c.data["/a"] == (list(range(10)) + [10, 15, 20, 25], [float(k) for k in list(range(10)) + [10, 15, 20, 25]])
    scen = load("fast")
    from teleop.shared.core.sim import simulate

    ref = simulate(scen, check=False).traces["x_s"]
    x = np.full(scen.steps, np.nan)
    x[:50] = ref[:50]
    assert _vs_sim(scen, x) == 0.0  # gap-free from step 0: checked
    x[20] = np.nan
    assert _vs_sim(scen, x) is None  # a gap: not checked
