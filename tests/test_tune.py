"""`teleop tune`: the batched closed loop against the simulator it stands in for.

Every number of a tune row comes from shared/commands/tune.py's own construction (gain rows over a reduced
state, a numpy recursion over the batch); here each is checked against the independent path:
`simulate()` (the Loop of supervisor, concealment, DGPC and plants, step by step), the poles of the
full loop by probing (`sim.closed_loop_poles`) and `metrics.prediction_floor`.
"""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np
import pytest
from teleop.shared import cli
from teleop.shared.commands import tune
from teleop.shared.commands.offline import metrics_of
from teleop.shared.core import metrics, sim
from teleop.shared.core.dgpc import NO_LIMITS
from teleop.shared.core.scenario import builtin

BASE = builtin()["paper-1"]

# (Hw, Hp, Hu, R), delay ratio, mass ratio: the paper's tunings, long and short horizons, light moves,
# the coupling G_m, an unstable loop
CASES = [
    ((5, 10, 6, 0.25), 1.0, 1.0),
    ((5, 10, 6, 1.0), 2.0, 1.0),     # paper-2
    ((3, 15, 4, 0.1), 1.0, 1.5),     # model-error-plus's plant
    ((1, 20, 6, 0.001), 0.5, 0.5),
    ((5, 25, 6, 0.25), 1.5, 1.0),    # Hp > d + 1: the coupling G_m of (27) is in the gain row
    ((1, 10, 6, 0.0005), 2.0, 0.5),  # unstable (|z| = 1.014): light slave, light moves
]


def _scenario(tuning, q, m, base=BASE):
    hw, hp, hu, r = tuning
    dq = round(q * base.dgpc.d)
    return replace(base, dgpc=replace(base.dgpc, Hw=hw, Hp=hp, Hu=hu, R=r), plant=base.plant.scaled_slave(m, m),
                   delay_ms=dq * base.Ts, delay_sm=dq * base.Ts, limits=NO_LIMITS)


@pytest.mark.parametrize(("tuning", "q", "m"), CASES)
def test_batched_loop_equals_simulate(tuning, q, m):
    """Traces of the batched recursion = simulate() with the limits off, to 1e-9 of their size; the
    spectral radius of the reduced matrix = that of the full loop probed by sim.closed_loop_poles."""
    dq = round(q * BASE.dgpc.d)
    G = tune.controller_gains(BASE, [tuning])
    P = tune.true_plants(BASE, np.array([m]))
    F_h = BASE.force(np.arange(BASE.steps) * BASE.Ts)
    tr = tune.simulate_batch(BASE, G, P, dq, dq, F_h)
    res = sim.simulate(_scenario(tuning, q, m), check=False)
    for k in ("x_m", "x_s", "u_s"):
        ref = res.traces[k]
        assert np.max(np.abs(tr[k][0] - ref)) <= 1e-9 * max(1.0, np.max(np.abs(ref))), k
    rho = np.max(np.abs(np.linalg.eigvals(tune.closed_loop_matrices(BASE, G, P, dq, dq)[0])))
    rho_ref = np.max(np.abs(res.poles))
    assert abs(rho - rho_ref) < 1e-9
    if tuning[3] == 0.0005:
        assert rho > 1.0  # the case is what it says: an unstable loop, and both paths agree on it
    # the design-independent floor against the metrics' state-space floor of this very run
    fl = res.traces["x_m"] - metrics.prediction_floor(res.traces["x_m"], res.traces["v_m"], res.traces["F_h"],
                                                      res.traces["F_e_felt"], BASE.plant, BASE.Ts, dq)
    assert np.max(np.abs(tune.floor_error(BASE, F_h, dq) - fl)) < 1e-12


def test_batch_of_many_designs_equals_one_at_a_time():
    """The batch mixes tunings and plants: each row is the design's own run (no cross-talk)."""
    tunings = [c[0] for c in CASES[:4]]
    masses = np.array([1.0, 1.5, 0.5, 1.25])
    G = tune.controller_gains(BASE, tunings)
    P = tune.true_plants(BASE, masses)
    F_h = BASE.force(np.arange(200) * BASE.Ts)
    tr = tune.simulate_batch(BASE, G, P, 30, 30, F_h)
    for i in range(4):
        one = tune.simulate_batch(BASE, G.take(np.array([i])), tune.Plants(P.As[i : i + 1], P.bs[i : i + 1]),
                                  30, 30, F_h)
        assert np.array_equal(one["u_s"][0], tr["u_s"][i])


def test_rows_equal_teleop_sim_metrics():
    """A tune row of the paper's tunings (within the limits) = `teleop sim`'s metrics of the same scenario
    (limits on: they never act), including the ratio to the floor (1.48 for paper-1)."""
    grid = tune.TuneGrid(R=(0.25, 1.0), Hp=(10,), Hw=(5,), Hu=(6,), delay_ratio=(1.0, 2.0), mass_ratio=(1.0,))
    res = tune.run(BASE, grid, workers=1)
    assert res.designs == 4
    for row in res.rows:
        scen = replace(_scenario((row["Hw"], row["Hp"], row["Hu"], row["R"]), row["delay_ratio"], 1.0),
                       limits=BASE.limits)
        m = metrics_of(sim.simulate(scen, check=False))
        assert row["within_limits"]
        assert m["supervisor"]["slave"]["time_in_state_s"]["TRACKING"] == pytest.approx(BASE.duration)
        for k in ("rms_error_m", "max_abs_u_s_N", "max_abs_du_s_N", "floor_ratio"):
            assert row[k] == pytest.approx(m[k], rel=1e-9, abs=1e-12), k
        assert row["floor_rms_m"] == pytest.approx(m["prediction_floor_rms_m"], rel=1e-9)
        assert row["spectral_radius"] == pytest.approx(m["spectral_radius"], abs=1e-9)
    p1 = next(r for r in res.rows if r["paper"] == "paper-1" and r["delay_ratio"] == 1.0)
    assert 1.47 < p1["floor_ratio"] <= 1.48 + 1e-3


def test_over_the_limits_is_flagged_and_the_real_loop_differs():
    """The linear map says when the actuator limits would act; there the limited loop is not the map's."""
    grid = tune.TuneGrid(R=(0.0005,), Hp=(10,), Hw=(1,), Hu=(6,), delay_ratio=(1.0,), mass_ratio=(1.0,))
    row = tune.run(BASE, grid, workers=1).rows[0]
    assert row["spectral_radius"] < 1.0
    assert row["max_abs_du_s_N"] > BASE.limits.du_max_N_per_s * BASE.Ts
    assert not row["within_limits"]
    real = metrics_of(sim.simulate(replace(_scenario((1, 10, 6, 0.0005), 1.0, 1.0), limits=BASE.limits),
                                   check=False))
    assert real["supervisor"]["slave"]["saturated_steps"] > 0
    assert real["rms_error_m"] != pytest.approx(row["rms_error_m"], rel=1e-6)


def test_bad_grids_and_scenarios_are_refused():
    with pytest.raises(ValueError, match="whole number of samples"):
        tune.run(BASE, tune.TuneGrid(delay_ratio=(0.33,)), workers=1)
    with pytest.raises(ValueError, match="R must be > 0"):
        tune.run(BASE, tune.TuneGrid(R=(0.0,)), workers=1)
    with pytest.raises(ValueError, match="no tuning"):
        tune.run(BASE, tune.TuneGrid(Hp=(4,), Hu=(4,)), workers=1)
    with pytest.raises(ValueError, match="placement = 'slave'"):
        tune.run(builtin()["paper-1-operator"], tune.TuneGrid(), workers=1)


def test_cli_writes_csv_figure_and_json(tmp_path, capsys):
    """`teleop tune` over two worker processes: the CSV has one row per design, the best nominal design
    is the least RMS / floor among those within the limits, the paper's rows are marked."""
    out = tmp_path / "tune"
    rc = cli.main(["tune", "--R", "0.01,0.25,1", "--Hp", "8,10", "--Hw", "1,5", "--Hu", "6",
                   "--delay-ratio", "1,2", "--mass-ratio", "1,1.5", "--workers", "2", "--out", str(out)])
    assert rc == 0
    rows = list(csv.DictReader((out / "tune.csv").open()))
    assert len(rows) == 3 * 2 * 2 * 1 * 2 * 2
    doc = json.loads((out / "tune.json").read_text())
    assert doc["designs"] == len(rows) and doc["designs_per_s"] > 0
    nominal = [r for r in rows if float(r["delay_ratio"]) == 1 and float(r["mass_ratio"]) == 1
               and r["within_limits"] == "True"]
    best = min(nominal, key=lambda r: float(r["floor_ratio"]))
    assert (int(best["Hw"]), int(best["Hp"]), float(best["R"])) == (doc["best_nominal"]["Hw"], doc["best_nominal"]["Hp"],
                                                                    doc["best_nominal"]["R"])
    assert {r["paper"] for r in rows} == {"", "paper-1", "paper-2"}
    assert (out / "tune.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "designs_per_s" in capsys.readouterr().out


def test_cli_refuses_a_malformed_list(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["tune", "--Hp", "10,ten"])
    assert exc.value.code == 2
    assert "comma-separated list of ints" in capsys.readouterr().err
