"""The DGPC as one linear map at run time (issue 9, item 2): dw(n) = g @ z, with z the registers
after the step's samples are loaded plus e (DGPCDesign._build_linear_map), against the predictive
form (25)-(31) that stays the reference (DGPC(fast=False), free_responses + K_opt).

Tolerances. The reference itself is not exact: its master predictor sums CARIMA coefficients F_m of
order 500 (7e5 at d = 1000) over three nearly equal positions, and F_m, G_m come out of long
Diophantine divisions (1e-12 relative at d = 20, 1e-9 at d = 1000). Against the same law in
extended precision (test_both_paths_against_exact_arithmetic) its dw is off by ~1e-13 m/sample^2,
which the Pi-free inversion scales by M / Ts^2 = 1000 N into ~1e-10 N of command; the run-time map
(state form of the master part) is off by ~2e-12 N. Two evaluations cannot agree better than the
worse of them: whole runs are held to 5e-11 of max |u_s| (measured: 3e-12 .. 1.4e-11; positions
to 1e-12 of their range, measured 7e-13), single steps from the same registers to a few units of
the rounding of one evaluation.
"""

from dataclasses import replace

import numpy as np
import pytest
from teleop.shared.commands.faultsweep import _gap_channel
from teleop.shared.core import dgpc as dgpc_mod
from teleop.shared.core.dgpc import DGPC, ActuatorLimits, DGPCConfig, DGPCDesign, _Ring
from teleop.shared.core.models import PlantParams
from teleop.shared.core.scenario import builtin
from teleop.shared.core.sim import simulate

EPS = np.finfo(float).eps


def _designs():
    p1 = builtin()["paper-1"]
    return {
        "paper-1": DGPCDesign(p1.dgpc, p1.model),
        "coupling": DGPCDesign(replace(p1.dgpc, Hp=30, Hw=1, Hu=8), p1.model),  # Hp > d + 1: G_m active
        "operator": DGPCDesign(replace(p1.dgpc, placement="operator"), p1.model),
        "d=0": DGPCDesign(replace(p1.dgpc, h=0.0), p1.model),
        "d=1000": DGPCDesign(DGPCConfig(Ts=0.001, h=1.0), p1.model),
    }


DESIGNS = _designs()


def _probe(D: DGPCDesign, k: np.ndarray) -> np.ndarray:
    """The reference law probed with unit vectors (it is exactly linear in z): rows k @ (I_1 - I_2)
    and I_1 at i = d."""
    c = DGPC(D, fast=False)
    out = np.zeros((2, D.z_size))
    for i in range(D.z_size):
        z = np.zeros(D.z_size)
        z[i] = 1.0
        assert c.unpack(z[:-1]) == D.z_size - 1
        ys, ym = c.free_responses(z[-1])
        out[0, i] = k @ (ym[1:] - ys)
        out[1, i] = ym[0]
    return out


@pytest.mark.parametrize("name", list(DESIGNS))
def test_gain_row_equals_the_reference_probed_with_unit_vectors(name):
    D = DESIGNS[name]
    probed = _probe(D, D.k_dgpc)
    np.testing.assert_allclose(D.g, probed[0], rtol=0, atol=1e-14 * np.abs(D.g).max())
    np.testing.assert_allclose(D.E_now, probed[1], rtol=0, atol=1e-14 * np.abs(D.E_now).max())
    # the soft row of the supervisor's resume is the same construction with another k
    k_soft = D.gain_row(D.cfg.R * 3e3)
    np.testing.assert_allclose(D.linear_row(k_soft), _probe(D, k_soft)[0], rtol=0,
                               atol=1e-14 * np.abs(D.linear_row(k_soft)).max())
    # z's layout is pack()'s, then e; the fe register is read only through a window
    assert D.z_size == DGPC(D).pack().size + 1
    lo, hi = D.lin_fe
    assert 0 <= lo < hi <= D.fe_len
    if name == "paper-1":  # F_e(n-2d .. n-d+1-Hp) of the master predictions, F_e(n) not (no coupling)
        assert (lo, hi) == (D.cfg.d - D.cfg.Hp + 1, 2 * D.cfg.d + 1)
    if name == "coupling":
        assert lo == 0 and np.abs(D.Gm).max() > 1e-8


class _QuietLimits(ActuatorLimits):
    """Clips but reports nothing (no anti-windup): a subclass whose apply the fast path must call."""

    def apply(self, u, u_prev, Ts):
        return super().apply(u, u_prev, Ts)[0], False


def _random_state(D: DGPCDesign, rng: np.random.Generator) -> np.ndarray:
    """Registers as a run fills them: histories that move smoothly at the period Ts (positions in m,
    forces in N, moves in m/sample^2), not independent values."""
    z = np.zeros(D.z_size - 1)
    o, sz, Ts = D.z_offsets, D.reg_sizes, D.cfg.Ts

    def history(n, scale):
        x, v = rng.normal() * scale, rng.normal() * scale
        return x - v * Ts * np.arange(n) + rng.normal(size=n) * scale * 1e-4

    for name, scale in (("ym", 0.3), ("yhat", 0.3), ("fe", 1.0), ("us", 1.0)):
        z[o[name] : o[name] + sz[name]] = history(sz[name], scale)
    z[o["um"] : o["um"] + 2] = rng.normal() * 0.5
    z[o["fh"]], z[o["fef"]] = rng.normal(size=2) * 0.5
    z[o["vhat"]] = rng.normal() * 0.3
    z[o["wprev"]] = rng.normal() * 1e-3 * (Ts / 0.05) ** 2
    z[o["dwprev"]] = rng.normal() * 1e-4 * (Ts / 0.05) ** 2
    return z


@pytest.mark.parametrize("name", ["paper-1", "coupling", "d=0", "d=1000"])
def test_one_step_of_both_paths_with_every_extra(name):
    """_solve, fast and reference, from the same registers: the paper's law, a target offset (the
    resume's virtual master), the governed soft row with its budget acting or not, and the
    actuator limits acting (anti-windup)."""
    D = DESIGNS[name]
    rng = np.random.default_rng(7)
    k_soft = D.gain_row(D.cfg.R * 3e3)
    M_gain = D.model_params.global_slave.M * D.cfg.gain
    cases = [{}, {"target": True}, {"soft": 1e9}, {"soft": 0.05}, {"soft": 1e9, "target": True},
             {"limits": True}, {"limits": True, "soft": 2.0, "target": True}, {"limits": "own apply"}]
    for case in cases:
        saturated = 0
        for _ in range(20):
            z = _random_state(D, rng)
            e = float(rng.normal() * 1e-3)
            lim = {True: ActuatorLimits(0.3, 2.0), "own apply": _QuietLimits(0.3, 2.0)}.get(
                case.get("limits"), dgpc_mod.NO_LIMITS)  # tight: they act
            target = (rng.normal(size=len(D.rows)) * 1e-2, 1e-2) if case.get("target") else None
            cs = [DGPC(D, lim, fast=f) for f in (True, False)]
            outs = []
            for c in cs:
                c.unpack(z)
                c.u_applied = 0.5
                if "soft" in case:
                    c.start_resume(k_soft, 0.0125, case["soft"])
                    c.alpha = 0.3
                outs.append(c._solve(e, target))
            f, r = outs
            # the rounding of one evaluation: eps x the terms it sums (M / Ts^2 more for the command)
            ze = np.append(z, e)
            tol_dw = 16 * EPS * (np.abs(D.g * ze).sum() + np.abs(D.linear_row(k_soft) * ze).sum()
                                 + 2 * np.abs(D.k_dgpc).sum() * 0.05)
            tol_x = 16 * EPS * (np.abs(D.E_now * ze).sum() + 1e-2)
            assert f.dw == pytest.approx(r.dw, rel=0, abs=tol_dw), case
            assert f.u_s == pytest.approx(r.u_s, rel=0, abs=tol_dw * M_gain + 1e-12), case
            assert f.x_m_pred == pytest.approx(r.x_m_pred, rel=0, abs=tol_x), case
            assert f.saturated == r.saturated and f.e == r.e, case
            assert cs[0].alpha == pytest.approx(cs[1].alpha, rel=0, abs=1e-9), case
            # registers after the step: v_hat moves by dw / Ts, u_s (operator register) by M dw / Ts^2
            np.testing.assert_allclose(cs[0].pack(), cs[1].pack(), rtol=0,
                                       atol=10 * tol_dw * max(M_gain, 1 / D.cfg.Ts))
            saturated += f.saturated
            clipped = abs(f.u_s) <= 0.3 + 1e-12
        assert (saturated >= 15) if case.get("limits") is True else (saturated == 0), case
        if case.get("limits") == "own apply":  # the subclass's apply is called on the fast path too
            assert clipped


def _exact_dw(D: DGPCDesign, regs: np.ndarray, sample: tuple[float, ...], fe: np.ndarray) -> np.longdouble:
    """dw of the paper's law in extended precision, straight from the models: the master predicted
    in state space from the sample (x_m, v_m) with F_h held and the known F_e(.-h) (eq. 26 without
    the CARIMA), the internal model's free response (25) from its registers, K_opt's first row."""
    L = np.longdouble
    A, B = D.master.Ad.astype(L), D.master.Bd[:, 0].astype(L)
    x_m, v_m, F_h, _, x_s, _ = sample
    imax = int(D.m_rows[-1])
    Apow = [np.eye(2, dtype=L)]
    for _ in range(imax):
        Apow.append(A @ Apow[-1])
    h = np.array([(Apow[lag - 1] @ B)[0] for lag in range(1, imax + 1)])
    U = L(F_h) - fe.astype(L)[D.fe_idx]
    X0 = np.array([x_m, v_m], dtype=L)
    pred = np.array([(Apow[i] @ X0)[0] + np.dot(h[i - 1 - np.arange(i)], U[:i]) for i in D.m_rows[1:]])
    o = D.z_offsets
    yh = regs[o["yhat"] : o["yhat"] + 3].astype(L)
    ys = D.Fs.astype(L) @ yh + D.Hs.astype(L) * L(regs[o["dwprev"]]) + (L(x_s) - yh[0])
    return D.k_dgpc.astype(L) @ (pred - ys)


@pytest.mark.parametrize("Ts,bound_fast,bound_ref", [(0.05, 1e-11, 1e-9), (0.001, 1e-7, 1e-1)])
def test_both_paths_against_exact_arithmetic(Ts, bound_fast, bound_ref):
    """Along a paper-1 run (at 20 Hz, and at 1 kHz with d = 1000), dw of the run-time map and of the
    reference against the law in extended precision on the same registers, in command units."""
    if np.finfo(np.longdouble).eps > 1e-17:
        pytest.skip("no extended precision on this platform")
    from teleop.shared.core.sim import Loop

    p1 = builtin()["paper-1"]
    N = 800 if Ts == 0.05 else 4000
    scen = replace(p1, dgpc=replace(p1.dgpc, Ts=Ts), duration=N * Ts)
    loop = Loop(scen, limits=dgpc_mod.NO_LIMITS)
    c = loop.ctrl.c
    assert c.fast
    D = c.D
    step = c.step
    errs: list[tuple[float, float]] = []
    n_at = [0]

    def spy(*args):
        n = n_at[0]
        n_at[0] += 1
        if n < N // 3 or n % (N // 40):
            return step(*args)
        assert len(args) == 6 or args[6] is None  # fault-free: the paper's law
        regs = c.pack()
        ref = DGPC(D, fast=False)
        ref.unpack(regs)
        r = ref.step(*args)
        out = step(*args)
        exact = _exact_dw(D, regs, args[:6], ref.fe)
        errs.append((float(abs(out.dw - exact)), float(abs(r.dw - exact))))
        return out

    c.step = spy
    F = scen.force(np.arange(N) * Ts)
    for n in range(N):
        loop.step(F[n])
    M_gain = D.model_params.global_slave.M * D.cfg.gain
    e_fast, e_ref = (np.array(errs) * M_gain).max(axis=0)
    assert len(errs) >= 20
    assert e_fast < bound_fast, f"run-time map: {e_fast:.3g} N off the exact law"
    assert e_ref < bound_ref, f"reference: {e_ref:.3g} N off the exact law"
    assert e_fast < e_ref  # measured: 2e-12 vs 1e-10 N at 20 Hz, 5e-9 vs 2e-3 N at 1 kHz


RUNS = {
    "paper-1": None,
    "paper-2": None,
    "model-error-plus": None,
    "model-error-minus": None,
    "paper-1-operator": None,
    "paper-1-gap": ("paper-1", "ms", 20, 10.0),  # 20 master samples lost at 10 s: HOLD, RESUMING
    "paper-1-legacy": None,  # supervisor off: pushed master history (the register form), no limits
}


def _run(name: str, fast: bool, monkeypatch):
    spec = RUNS[name]
    if name == "paper-1-legacy":
        from teleop.shared.core.supervisor import SupervisorConfig

        scen = replace(builtin()["paper-1"], supervisor=SupervisorConfig(enabled=False))
    else:
        scen = builtin()[spec[0] if spec else name]
    channel = _gap_channel(scen, *spec[1:]) if spec else None
    monkeypatch.setattr(dgpc_mod, "FAST", fast)
    return simulate(scen, check=False, channel=channel, poles=False)


@pytest.mark.parametrize("name", list(RUNS))
def test_whole_runs_fast_equals_reference(name, monkeypatch):
    ref = _run(name, False, monkeypatch)
    fast = _run(name, True, monkeypatch)
    a, b = fast.traces, ref.traces
    u_scale = np.abs(b["u_s"]).max()
    du = np.abs(a["u_s"] - b["u_s"]).max()
    dx = np.abs(a["x_s"] - b["x_s"]).max()
    assert np.array_equal(a["state"], b["state"]) and np.array_equal(a["saturated"], b["saturated"])
    assert du <= 5e-11 * u_scale, f"{name}: max |du_s| = {du:.3g} N = {du / u_scale:.3g} of max |u_s|"
    assert dx <= 1e-12 * np.ptp(b["x_s"]), f"{name}: max |dx_s| = {dx:.3g} m"
    np.testing.assert_allclose(a["x_m_pred"], b["x_m_pred"], rtol=0, atol=1e-12 * np.ptp(b["x_m"]))
    if name.startswith("model-error"):
        assert np.abs(b["e"]).max() > 0.1  # the plant is not the model: e carries it
    if name == "paper-1-gap":
        assert {2, 3} <= set(np.unique(b["state"]).astype(int))  # HOLD and RESUMING ran
        assert ref.supervisor["slave"]["holds"] == fast.supervisor["slave"]["holds"] == 1


def test_switching_paths_mid_run(monkeypatch):
    """The registers are the same object in both paths: half a run fast, half reference (and the
    other way round) is the all-reference run, to rounding."""
    from teleop.shared.core.sim import Loop

    scen = builtin()["paper-1"]
    F = scen.force(np.arange(scen.steps) * scen.Ts)
    runs = {}
    for first in (True, False):
        monkeypatch.setattr(dgpc_mod, "FAST", first)
        lp = Loop(scen)
        u = []
        for n in range(scen.steps):
            if n == scen.steps // 2:
                lp.ctrl.c.fast = not first
            u.append(lp.step(F[n])[0].u_s)
        runs[first] = np.array(u)
    ref = _run("paper-1", False, monkeypatch).traces["u_s"]
    for first in (True, False):
        assert np.abs(runs[first] - ref).max() <= 5e-11 * np.abs(ref).max()


def test_the_switch_selects_the_path(monkeypatch):
    from teleop.shared.core.sim import Loop

    scen = builtin()["paper-1"]
    for flag in (True, False):
        monkeypatch.setattr(dgpc_mod, "FAST", flag)
        assert Loop(scen).ctrl.c.fast is flag
    D = DESIGNS["paper-1"]
    assert DGPC(D, fast=False).fast is False and DGPC(D, fast=True).fast is True


def test_ring_registers_are_the_shifted_arrays():
    rng = np.random.default_rng(3)
    r = _Ring(5, spare=3)
    plain = np.zeros(5)
    for v in rng.normal(size=40):  # wraps every 3 pushes
        r.push(v)
        plain[1:] = plain[:-1]
        plain[0] = v
        assert np.array_equal(r.window, plain)
    # the controller's F_e and y_hat registers across the wrap of their buffers (spare 512)
    D = DESIGNS["paper-1"]
    c = DGPC(D)
    fe = np.zeros(D.fe_len)
    yh = np.zeros(D.reg_sizes["yhat"])
    for x in rng.normal(size=(1200, 6)) * 0.1:
        c.step(*x)
        fe[1:] = fe[:-1]
        fe[0] = x[5]
        assert np.array_equal(c.fe, fe)
        yh[1:] = yh[:-1]
        yh[0] = c.yhat[0]
        assert np.array_equal(c.yhat, yh)
    packed = c.pack()
    c2 = DGPC(D)
    c2.unpack(packed)
    assert np.array_equal(c2.pack(), packed)


def test_design_at_1khz_is_quick():
    import time

    t0 = time.perf_counter()
    D = DGPCDesign(DGPCConfig(Ts=0.001, h=1.0), PlantParams())
    assert time.perf_counter() - t0 < 5.0  # 3 s before the C = 1 division shortcut, ~0.2 s after
    assert D.cfg.d == 1000 and D.g.size == D.z_size


def test_bench_step_timing_runs_and_checks_the_answers():
    from teleop.shared.commands.bench import _recorded_inputs, dgpc_step_timing

    scen = replace(builtin()["paper-1"], duration=10.0)
    r = dgpc_step_timing(DESIGNS["paper-1"], _recorded_inputs(scen), repeat=1, limits=scen.limits)
    assert r["steps"] == scen.steps and r["fast_us"]["median"] > 0 and r["reference_us"]["median"] > 0
    assert r["max_abs_du_s_N"] <= 5e-11 * r["max_abs_u_s_N"] and r["max_abs_u_s_N"] > 0.1
