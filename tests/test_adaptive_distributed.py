"""Issue 22, distributed: `teleop run` with [playout] h = "auto" on the step-up delay trace against
`teleop sim --channel-config` (the same seeded channel): both ends' delay managers, the sealed
h_change agreement and the slave's re-designed DGPC give the offline run exactly."""

import json
import warnings
from pathlib import Path

import numpy as np
from teleop.shared.core import scenario
from teleop.shared.core.impairments import load_channel_config
from teleop.shared.core.sim import simulate
from test_distributed import run

ROOT = Path(__file__).resolve().parents[1]


def test_distributed_step_up_equals_offline(tmp_path):
    scen = tmp_path / "step-up-auto.toml"
    scen.write_text('base = "paper-1"\nduration = 20.0\ndelay_ms = 0.05\ndelay_sm = 0.05\n[dgpc]\nh = 0.05\n'
                    '[playout]\nh = "auto"\n')
    trace = ROOT / "scenarios" / "adaptive-h" / "step-up.txt"
    s = run(tmp_path, "--scenario", str(scen),
            channel=f'[ms]\ntrace_file = "{trace}"\n[sm]\ntrace_file = "{trace}"\n')
    parts = s["_out"] / "parts"
    # the offline run (what summary.json's same-faults difference is against), and where its inputs could
    # differ: a tick at which either end missed a sample the offline model did not (a scheduling stall of
    # the shared machine makes a sample late: measured, 66 ms stalls of both loops at once)
    chan = load_channel_config(tmp_path / "channel.toml", 0.0, 0.0)
    off = simulate(scenario.load(str(scen)), check=False, channel=chan, poles=False).traces
    sl_tr, op_tr = np.load(parts / "slave.npz"), np.load(parts / "operator.npz")
    n = len(sl_tr["x_s"])
    assert n == len(off["x_s"]) == 400
    differs = np.nonzero((sl_tr["concealed"] != off["concealed"][:n]) | (op_tr["concealed"] != off["op_concealed"][:n]))[0]
    if differs.size == 0:
        assert s["max_abs_diff_vs_sim_same_faults_m"] <= 1e-9, s["max_abs_diff_vs_sim_same_faults_m"]
    else:  # then equal up to the first such tick (its sample acts on the next state), and warned
        first = int(differs[0])
        np.testing.assert_array_equal(sl_tr["x_s"][: first + 1], off["x_s"][: first + 1])
        warnings.warn(f"a sample missing by the machine at tick {first}: same-faults difference "
                      f"{s['max_abs_diff_vs_sim_same_faults_m']:.3g} m after it", stacklevel=1)
    sl, op = (json.loads((parts / f"{r}.json").read_text()) for r in ("slave", "operator"))
    clean = differs.size == 0  # else a stall's late samples are real delays to the delay managers: they may act
    for doc, own in ((sl, "h_ms"), (op, "h_sm")):
        changes = [e for e in doc["events"] if e["kind"] == "h_changed"]
        assert changes and changes[-1]["detail"].startswith(f"{own} ")
        if clean:
            assert len(changes) == 1 and changes[0]["detail"].startswith(f"{own} 0.05 s -> 0.8 s (d 1 -> 16)")
            assert doc["adaptive"]["h_own_s"] == doc["adaptive"]["h_back_s"] == 0.8
        else:  # a stall's delays raised h too (seen: 0.9 s after an 850 ms stall at 2.5 s), lowered slowly since:
            # whatever it went through, it ends covering the step's 0.765 s (d + 1 periods) and both ends agree
            for h in (doc["adaptive"]["h_own_s"], doc["adaptive"]["h_back_s"]):
                assert 0.765 <= h + 0.05 and h <= 1.5
        assert doc["adaptive"]["late_changes"] == 0  # every h_change reached the other end before its tick
        assert not doc["ctl_rejected"].get("bad_h_change") and not doc["ctl_rejected"].get("not_this_run")
    assert sl["adaptive"]["designs"] == 40 and sl["adaptive"]["design_ms_total"] > 0  # d = 1 .. 40, timed
    print(f"\nslave: 40 designs in {sl['adaptive']['design_ms_total']:.0f} ms (largest "
          f"{sl['adaptive']['design_ms_max']:.1f} ms); same-faults difference {s['max_abs_diff_vs_sim_same_faults_m']}")
    holds = [e for e in sl["events"] if e["kind"] == "hold_entered"]
    if clean:  # (after a stall h may already be above the step when it comes: no gap to ride out, or a later one)
        assert sl["master_in"]["retaken"] > 0 and op["feedback"]["retaken"] > 0  # the raise rewound onto the gap's late copies
        assert any(e["detail"].startswith("link_lost") and 200 <= e["n"] <= 210 for e in holds)  # the step's gap
        assert len(holds) == 1  # ... and nothing else: no hold for h too low
