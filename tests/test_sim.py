"""The paper's results, offline: stability and tracking bounds, baselines, and the simulator's
own consistency (linear closed-loop map, metrics)."""

import json
from dataclasses import replace

import numpy as np
import pytest
from teleop.shared.commands.offline import metrics_of
from teleop.shared.core.metrics import prediction_floor
from teleop.shared.core.scenario import builtin, from_toml, load
from teleop.shared.core.sim import Loop, closed_loop_matrix, simulate


@pytest.fixture(scope="module")
def results():
    names = ["paper-1", "paper-2", "model-error-plus", "model-error-minus", "paper-1-operator",
             "paper-2-operator", "model-error-plus-operator", "model-error-minus-operator",
             "paper-1-pd", "paper-1-openloop"]
    return {n: metrics_of(simulate(builtin()[n])) for n in names}


def test_paper1_stable_and_near_the_prediction_floor(results):
    m = results["paper-1"]
    assert m["stable"] and m["spectral_radius"] < 0.99
    # the bar: within 1.5x of what any controller with data h old and F_h held can do
    assert m["rms_error_m"] <= 1.5 * m["prediction_floor_rms_m"]
    # and far better than a slave that replays the delayed master
    assert m["rms_error_m"] < 0.25 * m["rms_lag_m"]
    assert m["rms_reference_m"] > 0.3  # the profile actually moves the master


def test_paper2_true_delay_twice_the_design_is_stable(results):
    """Bounds from the maths, not from a run: with plant = model the internal-model error is zero
    whatever the delay (the delay only ages the master data), so the slave tracks the master as it
    was d_true - d samples earlier as well as the nominal loop tracks it: the error is at most the
    nominal loop's (same tuning, delays = h) plus the RMS of x_m(n) - x_m(n - (d_true - d)); and no
    controller with data 2 s old and F_h held beats the 2 s prediction floor."""
    m = results["paper-2"]
    assert m["stable"]
    scen = builtin()["paper-2"]
    res = simulate(scen, poles=False)
    tr = res.traces
    assert np.abs(tr["e"]).max() < 1e-12
    nominal = metrics_of(simulate(replace(scen, delay_ms=scen.dgpc.h, delay_sm=scen.dgpc.h), poles=False))
    extra = scen.samples(scen.delay_ms) - scen.dgpc.d
    lag = np.sqrt(np.mean((tr["x_m"][extra:] - tr["x_m"][:-extra]) ** 2))
    assert m["prediction_floor_rms_m"] < m["rms_error_m"] <= nominal["rms_error_m"] + lag


@pytest.mark.parametrize("name", ["model-error-plus", "model-error-minus"])
def test_model_error_variants_are_stable_and_track(results, name):
    m = results[name]
    assert m["stable"]
    assert m["rms_error_m"] < 2.5 * m["prediction_floor_rms_m"]


def test_internal_model_matches_the_nominal_plant():
    """Nominal plant = model: the internal-model error e is zero to rounding (no drift)."""
    res = simulate(builtin()["paper-1"])
    assert np.abs(res.traces["e"]).max() < 1e-12
    assert np.abs(simulate(builtin()["model-error-plus"]).traces["e"]).max() > 1e-3


def test_baselines_track_worse(results):
    dgpc = results["paper-1"]["rms_error_m"]
    assert results["paper-1-pd"]["rms_error_m"] >= 3 * dgpc
    assert results["paper-1-openloop"]["rms_error_m"] >= 3 * dgpc


def test_paper_placement_equals_slave_placement_nominally(results):
    """Nominally both placements are the same system (tests/test_placement.py compares the traces)."""
    a, b = results["paper-1"], results["paper-1-operator"]
    assert b["stable"]
    assert b["rms_error_m"] == pytest.approx(a["rms_error_m"], rel=1e-9)


@pytest.mark.parametrize("name", ["paper-2", "model-error-minus"])
def test_paper_placement_is_unstable_where_the_readme_says(results, name):
    """docs/placement.md: with the 2d-old e of (29), the paper's placement does not survive the paper's
    own simulation 2 nor -50 % slave mass, where the slave placement is stable."""
    op, sl = results[f"{name}-operator"], results[name]
    assert sl["stable"] and not op["stable"]
    assert op["rms_error_m"] > 3 * sl["rms_error_m"]


def test_paper_placement_at_plus_50_is_stable_but_worse(results):
    op, sl = results["model-error-plus-operator"], results["model-error-plus"]
    assert op["stable"] and sl["stable"]
    assert op["spectral_radius"] > sl["spectral_radius"]
    assert op["rms_error_m"] > 3 * sl["rms_error_m"]


def test_linear_closed_loop_map_reproduces_the_simulator():
    """x(n+1) = A x(n) + b F_h(n), with A and b probed from one step, equals the simulator run."""
    scen = replace(builtin()["paper-1"], duration=10.0)
    A = closed_loop_matrix(scen)
    loop = Loop(scen)
    n = loop.pack().size
    loop.unpack(np.zeros(n))
    loop.step(1.0)
    b = loop.pack()
    res = simulate(scen, check=False)
    x = np.zeros(n)
    xs = []
    for f in scen.force(res.t):
        xs.append(x[2])  # slave position sits at index 2 of the flat state
        x = A @ x + b * f
    np.testing.assert_allclose(xs, res.traces["x_s"], atol=1e-12)


def test_prediction_floor_equals_the_controllers_master_prediction():
    res = simulate(builtin()["paper-1"])
    s = res.scen
    tr = res.traces
    floor = prediction_floor(tr["x_m"], tr["v_m"], tr["F_h"], tr["F_e_felt"], s.plant, s.Ts, s.dgpc.d)
    np.testing.assert_allclose(floor, tr["x_m_pred"], atol=1e-10)


def test_toml_scenario_and_csv_force(tmp_path):
    csv = tmp_path / "f.csv"
    csv.write_text("t,F_h\n0,0\n1,0\n2,1\n10,1\n")
    toml = tmp_path / "mine.toml"
    toml.write_text('base = "paper-1"\nduration = 5.0\n[dgpc]\nR = 0.5\n[plant.slave]\nM = 3.0\n'
                    '[force]\ncsv = "f.csv"\n')
    s = from_toml(toml)
    assert (s.name, s.duration, s.dgpc.R, s.plant.slave.M, s.model.slave.M) == ("mine", 5.0, 0.5, 3.0, 2.5)
    assert s.force(np.array([0.5, 1.5, 3.0])) == pytest.approx([0.0, 0.5, 1.0])
    assert load(str(toml)).name == "mine"
    # an integer where a number is expected is a number (TOML writes 1 for 1.0)
    toml.write_text('[dgpc]\nR = 1\nQ = 2\n[plant.slave]\nM = 3\n')
    s = from_toml(toml)
    assert (s.dgpc.R, s.dgpc.Q, s.plant.slave.M) == (1, 2, 3)


@pytest.mark.parametrize("body,msg", [
    ("durration = 3\n", "unknown key"),
    ("[dgpc]\nHq = 3\n", r"\[dgpc\]: unknown key"),
    ("[dgpc]\nh = 0.33\n", "multiple of Ts"),
    ("[force]\nprofile = \"nope\"\n", "unknown force profile"),
    ("[plant.slave]\nM = -1.0\n", "slave.M"),
    ("this is not toml\n", "not valid TOML"),
    # types (issue 11): a message that says what to change, not a traceback
    ('[dgpc]\nHp = "10"\n', r"\[dgpc\]: dgpc.Hp = '10' must be an integer"),
    ("[dgpc]\nHp = 10.5\n", r"\[dgpc\]: dgpc.Hp = 10.5 must be an integer"),
    ("[dgpc]\nHu = true\n", r"\[dgpc\]: dgpc.Hu = True must be an integer"),
    ('[dgpc]\nR = "0.5"\n', r"\[dgpc\]: dgpc.R = '0.5' must be a number"),
    ("[dgpc]\nplacement = 3\n", r"dgpc.placement = 3 must be one of 'slave', 'operator'"),
    ('[plant.slave]\nM = "2.5"\n', r"\[plant.slave\]: plant.slave.M = '2.5' must be a number"),
    ('[limits]\nu_max_N = "10"\n', r"limits.u_max_N = '10' must be a number"),
    ("[supervisor]\nenabled = 1\n", r"supervisor.enabled = 1 must be true or false"),
    ("[supervisor]\nmax_conceal = 2.5\n", r"supervisor.max_conceal = 2.5 must be an integer"),
    ('duration = "40"\n', r"duration = '40' must be a number"),
    ("controller = 1\n", r"controller = 1 must be a string"),
    ("dgpc = 3\n", r"dgpc = 3: must be a table"),
    ("plant = 3\n", r"plant = 3: must be a table"),
    ("[force]\nprofile = 3\n", r"\[force\] takes exactly one of"),
    ("transport_margin = 1.5\n", r"transport_margin = 1.5 s must be between 0 and min\(delay_ms, delay_sm\) = 1.0"),
    ("transport_margin = -0.01\n", r"transport_margin = -0.01 s must be between 0"),
    ('transport_margin = "5 ms"\n', r"transport_margin = '5 ms' must be a number"),
])
def test_bad_scenarios_are_refused(tmp_path, body, msg):
    p = tmp_path / "bad.toml"
    p.write_text(body)
    with pytest.raises(ValueError, match=msg):
        from_toml(p)


def test_bad_force_csv(tmp_path):
    from teleop.shared.core.forces import ForceProfile

    p = tmp_path / "f.csv"
    p.write_text("time,force\n0,1\n")
    with pytest.raises(ValueError, match="t,F_h"):
        ForceProfile.from_csv(p)
    p.write_text("t,F_h\n1,0\n0,1\n")
    with pytest.raises(ValueError, match="increasing"):
        ForceProfile.from_csv(p)


def test_cli_sim_writes_metrics_figure_and_recording(tmp_path):
    from teleop.shared.cli import main
    from teleop.shared.views.rerun_log import read_scalars

    out = tmp_path / "o"
    assert main(["sim", "--scenario", "fast", "--out", str(out)]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    for key in ("rms_error_m", "max_error_m", "rms_reference_m", "prediction_floor_rms_m", "rms_lag_m",
                "stable", "closed_loop_poles_abs"):
        assert key in doc
    assert doc["stable"] is True
    png = (out / "figure.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000
    rr = read_scalars(out / "recording.rrd")
    res = simulate(load("fast"))
    np.testing.assert_allclose(rr["/positions/x_s"], res.traces["x_s"], atol=1e-12)


def test_cli_refuses_bad_input(tmp_path, capsys):
    from teleop.shared.cli import main

    assert main(["sim", "--scenario", "no-such", "--out", str(tmp_path)]) == 2
    assert "unknown scenario" in capsys.readouterr().err


def test_the_results_table_is_what_the_simulator_gives(results):
    """docs/results.md's rows (one per placement and scenario) against `teleop sim`'s metrics, and the
    stability map's CSV (docs/placement.md) at the named scenarios against their poles."""
    import csv
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    rows = {}
    for line in (root / "docs" / "results.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 9 and cells[0] in results:
            rows[cells[0]] = cells
    assert set(rows) == set(results)
    for name, cells in rows.items():
        m = results[name]
        assert float(cells[3]) == pytest.approx(m["rms_error_m"], abs=5e-5), name
        assert float(cells[4]) == pytest.approx(m["max_error_m"], abs=5e-4), name
        assert float(cells[6]) == pytest.approx(m["floor_ratio"], abs=5e-3), name
        stable, rho = cells[8].replace("*", "").split("(")[0].strip(), float(cells[8].split("(")[1].split(")")[0])
        assert (stable == "yes") == m["stable"], name
        assert rho == pytest.approx(m["spectral_radius"], abs=5e-4), name
    with open(root / "docs" / "figures" / "stability_map.csv") as f:
        grid = {(r["tuning"], r["placement"], float(r["delay_ratio"]), float(r["mass_ratio"])): float(r["spectral_radius"])
                for r in csv.DictReader(f)}
    named = {"paper-1": ("paper-1", 1.0, 1.0), "paper-2": ("paper-2", 2.0, 1.0),
             "model-error-plus": ("paper-1", 1.0, 1.5), "model-error-minus": ("paper-1", 1.0, 0.5)}
    for name, (tuning, dr, mr) in named.items():
        for placement, key in (("slave", name), ("operator", f"{name}-operator")):
            assert grid[(tuning, placement, dr, mr)] == pytest.approx(results[key]["spectral_radius"], abs=1e-6), key
