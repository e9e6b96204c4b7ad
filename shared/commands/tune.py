"""`teleop tune`: a vectorised tuning map of the DGPC over (R, H_p, H_w, H_u) and plant mismatch.

What is computed (docs/tuning.md): for every design, i.e. a tuning (H_w, H_p, H_u, R; Q = 1) and a
mismatch (true delay / design delay h, the same both ways; true slave mass / model mass, with the
slave damping scaled alike, as the model-error scenarios do), on the slave placement with the
supervisor fault-free:

* the spectral radius of the closed loop (the poles of `sim.closed_loop_poles`, limits off);
* a run of the scenario's length on the chosen force profile: RMS of x_s - x_m, the prediction
  floor (held F_h, notes section 2) and their ratio, max |u_s| and max |u_s(n) - u_s(n-1)|.

The loop is **linear: the actuator limits are off** (they are the only nonlinearity of a
fault-free run). Each row says whether the linear run stays within the scenario's limits
(`within_limits`); where it does, `teleop sim` gives the same run (the limits never act), where it
does not, the real loop saturates and differs.

Why it is fast. One DGPC step is a gain row over its registers (DGPCDesign.linear_row, the
state form that `DGPC(fast=True)` runs); K_opt's first row for any R comes from the same Theta
(gain_row), so one DGPCDesign per (H_w, H_p, H_u) serves every R. The closed loop is then a small
linear system whose state is
    s(n) = [X_m(n - d_ms), X_s(n), F_e(n-1) .. F_e(n-L), y_hat(n), y_hat(n-1), y_hat(n-2),
            v_hat(n), w(n-1), dw(n-1)],     L = max(2d, d_ms + d_sm),
(the master enters the slave's loop only through its delayed state, so only that is kept): its
poles are the eigenvalues of a matrix of 10 + L rows (batched numpy eigvals), and a 40 s run is
one recursion over all designs of a delay group at once (numpy over the batch). Both are checked
against `sim.closed_loop_poles` and `simulate()` (tests/test_tune.py).

The floor does not depend on the design: x_m(n) - x_hat_m(n) = sum_c h_m(d-1-c) (F_h(m0+c) -
F_h(m0-1)), m0 = n - d (the felt forces, known to the predictor, cancel), so it is one vector per
true delay (checked against metrics.prediction_floor).
"""

from __future__ import annotations

import csv
import json
import os
import resource
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from itertools import product
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.dgpc import DGPCDesign
from ..core.forces import ForceProfile
from ..core.models import DiscreteMech
from ..core.scenario import Scenario

if TYPE_CHECKING:  # only for the annotations: matplotlib is imported when a heatmap is drawn
    from matplotlib.axes import Axes
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

PAPER_TUNINGS = {"paper-1": (5, 10, 6, 0.25), "paper-2": (5, 10, 6, 1.0)}  # (Hw, Hp, Hu, R), Q = 1


@dataclass(frozen=True)
class TuneGrid:
    R: tuple[float, ...] = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0)
    Hp: tuple[int, ...] = (5, 6, 8, 10, 12, 15, 20)
    Hw: tuple[int, ...] = (1, 3, 5)
    Hu: tuple[int, ...] = (2, 4, 6)
    delay_ratio: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5)
    mass_ratio: tuple[float, ...] = (0.5, 1.0, 1.5)

    def tunings(self) -> list[tuple[int, int, int, float]]:
        """(Hw, Hp, Hu, R) with 1 <= Hw <= Hp and 1 <= Hu < Hp (the paper's Hu < Hp)."""
        return [(hw, hp, hu, r) for hp, hw, hu, r in product(self.Hp, self.Hw, self.Hu, self.R)
                if 1 <= hw <= hp and 1 <= hu < hp]

    def validate(self, scen: Scenario) -> None:
        problems = []
        for name in ("R", "Hp", "Hw", "Hu", "delay_ratio", "mass_ratio"):
            if not getattr(self, name):
                problems.append(f"--{name.replace('_', '-')} is empty")
        if any(not (r > 0 and np.isfinite(r)) for r in self.R):
            problems.append("every R must be > 0")
        if any(not (m > 0 and np.isfinite(m)) for m in self.mass_ratio):
            problems.append("every mass ratio must be > 0")
        d = scen.dgpc.d
        for q in self.delay_ratio:
            if not q >= 0 or abs(q * d - round(q * d)) > 1e-9:
                problems.append(f"delay ratio {q:g}: ratio x d = {q * d:g} must be a whole number of samples "
                                f"(d = {d}); pick multiples of 1/{d}")
        if not self.tunings():
            problems.append("no tuning with 1 <= Hw <= Hp and 1 <= Hu < Hp in the grid")
        if problems:
            raise ValueError("tune grid: " + "; ".join(problems))


@dataclass
class Gains:
    """dw(n) as a row over the closed-loop signals, one row per tuning (batched)."""

    x: np.ndarray    # (B, 2) on X_m(m0)
    fh: np.ndarray   # (B,) on F_h(m0 - 1)
    fe: np.ndarray   # (B, 2d + 1) on F_e(n), .., F_e(n - 2d)
    y: np.ndarray    # (B, 3) on y_hat(n), y_hat(n-1), y_hat(n-2)
    vh: np.ndarray
    wp: np.ndarray
    dwp: np.ndarray
    e: np.ndarray

    def take(self, idx: np.ndarray) -> Gains:
        return Gains(*(getattr(self, f)[idx] for f in ("x", "fh", "fe", "y", "vh", "wp", "dwp", "e")))


def controller_gains(scen: Scenario, tunings: list[tuple[int, int, int, float]]) -> Gains:
    """The state-form gain rows of every tuning: one DGPCDesign per (Hw, Hp, Hu), gain_row per R."""
    designs: dict[tuple[int, int, int], DGPCDesign] = {}
    d = scen.dgpc.d
    rows = []
    for hw, hp, hu, r in tunings:
        key = (hw, hp, hu)
        if key not in designs:
            designs[key] = DGPCDesign(replace(scen.dgpc, Hw=hw, Hp=hp, Hu=hu, R=r), scen.model)
        D = designs[key]
        g = D.linear_row(D.gain_row(r), state_form=True)
        o = {k: 2 + v for k, v in D.z_offsets.items()}
        used = np.zeros(g.size, bool)
        idx = [0, 1, o["fh"], *range(o["fe"], o["fe"] + 2 * d + 1), o["yhat"], o["yhat"] + 1, o["yhat"] + 2,
               o["vhat"], o["wprev"], o["dwprev"], o["e"]]
        used[idx] = True
        if np.any(g[~used] != 0.0):
            raise ArithmeticError("tune: a gain outside the registers the closed loop keeps")
        rows.append(g[idx])
    G = np.array(rows)
    n_fe = 2 * d + 1
    return Gains(G[:, 0:2], G[:, 2], G[:, 3 : 3 + n_fe], G[:, 3 + n_fe : 6 + n_fe], G[:, 6 + n_fe],
                 G[:, 7 + n_fe], G[:, 8 + n_fe], G[:, 9 + n_fe])


@dataclass
class Plants:
    """Per design: the true global slave (ZOH) and the common parts."""

    As: np.ndarray  # (B, 2, 2)
    bs: np.ndarray  # (B, 2)


def true_plants(scen: Scenario, mass_ratios: np.ndarray) -> Plants:
    As, bs = [], []
    cache: dict[float, DiscreteMech] = {}
    for m in mass_ratios.tolist():
        if m not in cache:
            cache[m] = DiscreteMech.from_params(scen.plant.scaled_slave(m, m).global_slave, scen.Ts)
        As.append(cache[m].Ad)
        bs.append(cache[m].Bd[:, 0])
    return Plants(np.array(As), np.array(bs))


def _common(scen: Scenario) -> dict:
    D0 = DGPCDesign(scen.dgpc, scen.model)
    gs = scen.model.global_slave
    m = DiscreteMech.from_params(scen.plant.master, scen.Ts)
    env = scen.plant.env
    return {"Am": m.Ad, "bm": m.Bd[:, 0], "Ad": D0.model.Ad, "bd": D0.model.Bd[:, 0],
            "Mg": gs.M * scen.dgpc.gain, "Bmod": gs.B, "Kmod": gs.K, "Ke": env.K, "Be": env.B}


def closed_loop_matrices(scen: Scenario, G: Gains, P: Plants, d_ms: int, d_sm: int) -> np.ndarray:
    """(B, n, n): the one-step map of s(n) (module docstring) at F_h = 0, limits off."""
    c = _common(scen)
    d = scen.dgpc.d
    L = max(2 * d, d_ms + d_sm, 1)
    B = G.fh.shape[0]
    n = 10 + L
    ixm, ixs, ife, iy, ivh, iwp, idwp = 0, 2, 4, 4 + L, 7 + L, 8 + L, 9 + L
    A = np.zeros((B, n, n))
    Ke, Be = c["Ke"], c["Be"]

    def fe_row(k: int) -> np.ndarray:
        """F_e(n - k) as a row over s."""
        r = np.zeros(n)
        if k == 0:
            r[ixs], r[ixs + 1] = Ke, Be
        else:
            r[ife + k - 1] = 1.0
        return r

    fe_rows = np.array([fe_row(k) for k in range(2 * d + 1)])  # (2d+1, n)
    dw = G.fe @ fe_rows                                        # (B, n)
    dw[:, ixm : ixm + 2] += G.x
    dw[:, iy : iy + 3] += G.y
    dw[:, ivh] += G.vh
    dw[:, iwp] += G.wp
    dw[:, idwp] += G.dwp
    dw[:, ixs] += G.e                                          # e = x_s - y_hat(n)
    dw[:, iy] -= G.e
    w = dw.copy()
    w[:, iwp] += 1.0                                           # (31)
    u = c["Mg"] * w                                            # Pi-free inversion (7)
    u[:, ivh] += c["Bmod"]
    u[:, iy] += c["Kmod"]
    # delayed master: X_m(n+1-d_ms) = A_m X_m(n-d_ms) + b_m (F_h(n-d_ms) - F_e(n-d_ms-d_sm))
    A[:, ixm : ixm + 2, ixm : ixm + 2] = c["Am"]
    A[:, ixm : ixm + 2, :] -= np.outer(c["bm"], fe_row(d_ms + d_sm))
    A[:, ixs : ixs + 2, ixs : ixs + 2] = P.As
    A[:, ixs : ixs + 2, :] += P.bs[:, :, None] * u[:, None, :]
    A[:, ife, ixs], A[:, ife, ixs + 1] = Ke, Be
    for k in range(1, L):
        A[:, ife + k, ife + k - 1] = 1.0
    Ad, bd = c["Ad"], c["bd"]
    A[:, iy, iy], A[:, iy, ivh] = Ad[0, 0], Ad[0, 1]
    A[:, iy, :] += bd[0] * w
    A[:, iy + 1, iy] = 1.0
    A[:, iy + 2, iy + 1] = 1.0
    A[:, ivh, iy], A[:, ivh, ivh] = Ad[1, 0], Ad[1, 1]
    A[:, ivh, :] += bd[1] * w
    A[:, iwp, :] = w
    A[:, idwp, :] = dw
    return A


def simulate_batch(scen: Scenario, G: Gains, P: Plants, d_ms: int, d_sm: int, F_h: np.ndarray
                   ) -> dict[str, np.ndarray]:
    """The linear loop (limits off) over len(F_h) periods for all B designs at once: the signals of
    `simulate()` (x_m, x_s, u_s at each step n, before the step), each (B, N)."""
    c = _common(scen)
    d = scen.dgpc.d
    N = len(F_h)
    B = G.fh.shape[0]
    pad = max(2 * d, d_sm, 1)
    Fe = np.zeros((B, pad + N))             # F_e(n) at column pad + n; zeros before the start
    xm_h = np.zeros((B, N + 1))
    vm_h = np.zeros((B, N + 1))
    xs_h = np.zeros((B, N))
    us_h = np.zeros((B, N))
    Fh = np.concatenate([[0.0], np.asarray(F_h, float)])  # F_h(k) at k + 1, F_h(-1) = 0
    xm = np.zeros(B)
    vm = np.zeros(B)
    xs = np.zeros(B)
    vs = np.zeros(B)
    y0 = np.zeros(B)
    y1 = np.zeros(B)
    y2 = np.zeros(B)
    vh = np.zeros(B)
    wp = np.zeros(B)
    dwp = np.zeros(B)
    gfe = np.ascontiguousarray(G.fe[:, ::-1])  # columns F_e(n-2d) .. F_e(n): the order of the history
    gx0, gx1 = G.x[:, 0], G.x[:, 1]
    gy0, gy1, gy2 = G.y[:, 0], G.y[:, 1], G.y[:, 2]
    As, bs = P.As, P.bs
    s00, s01, s10, s11 = As[:, 0, 0], As[:, 0, 1], As[:, 1, 0], As[:, 1, 1]
    sb0, sb1 = bs[:, 0], bs[:, 1]
    (m00, m01), (m10, m11) = c["Am"]
    mb0, mb1 = c["bm"]
    (a00, a01), (a10, a11) = c["Ad"]
    b0, b1 = c["bd"]
    Mg, Bmod, Kmod, Ke, Be = c["Mg"], c["Bmod"], c["Kmod"], c["Ke"], c["Be"]
    for n in range(N):
        xs_h[:, n] = xs
        Fe[:, pad + n] = Ke * xs + Be * vs                       # (3)
        m0 = n - d_ms
        if m0 > 0:
            xm0, vm0, fh0 = xm_h[:, m0], vm_h[:, m0], Fh[m0]      # sample of state m0: F_h(m0 - 1)
            dw = gx0 * xm0 + gx1 * vm0 + G.fh * fh0
        else:
            dw = np.zeros(B)
        dw += np.einsum("bk,bk->b", gfe, Fe[:, pad + n - 2 * d : pad + n + 1])
        e = xs - y0
        dw += gy0 * y0 + gy1 * y1 + gy2 * y2 + G.vh * vh + G.wp * wp + G.dwp * dwp + G.e * e
        w = wp + dw                                              # (31)
        u = Mg * w + Bmod * vh + Kmod * y0                       # (7)
        us_h[:, n] = u
        y0, y1, y2, vh = a00 * y0 + a01 * vh + b0 * w, y0, y1, a10 * y0 + a11 * vh + b1 * w
        wp, dwp = w, dw
        xs, vs = s00 * xs + s01 * vs + sb0 * u, s10 * xs + s11 * vs + sb1 * u
        um = Fh[n + 1] - Fe[:, pad + n - d_sm]                   # F_h(n) - F_e felt(n)
        xm, vm = m00 * xm + m01 * vm + mb0 * um, m10 * xm + m11 * vm + mb1 * um
        xm_h[:, n + 1], vm_h[:, n + 1] = xm, vm
    return {"x_m": xm_h[:, :N], "x_s": xs_h, "u_s": us_h}


def floor_error(scen: Scenario, F_h: np.ndarray, d_true: int) -> np.ndarray:
    """x_m(n) - x_hat_m(n | data up to n - d, F_h held), for any design (module docstring)."""
    hm = DiscreteMech.from_params(scen.plant.master, scen.Ts).pulse_response(max(d_true, 1))
    N = len(F_h)
    Fh = np.concatenate([np.zeros(d_true + 1), np.asarray(F_h, float)])  # F_h(k) at k + d + 1
    out = np.zeros(N)
    for n in range(N):
        m0 = n - d_true
        held = Fh[m0 - 1 + d_true + 1] if m0 >= 1 else 0.0
        fut = Fh[m0 + d_true + 1 : n + d_true + 1]  # F_h(m0 .. n-1)
        out[n] = hm[d_true - 1 - np.arange(d_true)] @ (fut - held) if d_true else 0.0
    return out


def _rms(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.square(x), axis=-1))


def _work(args: tuple) -> dict[str, np.ndarray]:
    scen, G, masses, q = args
    d = scen.dgpc.d
    dq = round(q * d)
    P = true_plants(scen, np.asarray(masses, float))
    with np.errstate(all="ignore"):  # unstable designs overflow: their rows say so (rho >= 1)
        A = closed_loop_matrices(scen, G, P, dq, dq)
        rho = np.max(np.abs(np.linalg.eigvals(A)), axis=1)
        F_h = scen.force(np.arange(scen.steps) * scen.Ts)
        tr = simulate_batch(scen, G, P, dq, dq, F_h)
        err = tr["x_s"] - tr["x_m"]
        u = tr["u_s"]
        return {"spectral_radius": rho, "rms_error_m": _rms(err), "max_abs_u_s_N": np.max(np.abs(u), axis=1),
                "max_abs_du_s_N": np.max(np.abs(np.diff(u, axis=1)), axis=1)}


@dataclass
class TuneResult:
    rows: list[dict]
    designs: int
    seconds: float
    workers: int
    grid: TuneGrid
    scenario: str
    force: str
    cpu_seconds: float = float("nan")  # this process and its workers: the cost, whatever the machine's load

    @property
    def designs_per_s(self) -> float:
        return self.designs / self.seconds

    @property
    def designs_per_cpu_s(self) -> float:
        return self.designs / self.cpu_seconds


def _run_jobs(jobs: list[tuple], sizes: list[int], workers: int, quiet: bool) -> list[dict[str, np.ndarray]]:
    """The chunks, in order, over `workers` processes (1: in this process), with a bar counting designs
    on a terminal (shared/views/progress.py)."""
    from ..views.progress import counter

    with counter(sum(sizes), "teleop tune", quiet=quiet, unit="design") as bar:
        if workers <= 1:
            outs = []
            for j, n in zip(jobs, sizes, strict=True):
                outs.append(_work(j))
                bar.update(n)
            return outs
        # spawn: BLAS threads pinned to one per worker before numpy loads (two workers share 2 cores)
        env = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
        os.environ.update(dict.fromkeys(env, "1"))
        try:
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as ex:
                outs = []
                for out, n in zip(ex.map(_work, jobs), sizes, strict=True):  # in order, as each chunk ends
                    outs.append(out)
                    bar.update(n)
                return outs
        finally:
            for k, v in env.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def run(scen: Scenario, grid: TuneGrid, workers: int = 2, chunk: int = 400, quiet: bool = False) -> TuneResult:
    """Every design of the grid: tunings x delay ratios x mass ratios. Work units are chunks of one
    delay ratio (one matrix size), spread over `workers` processes (1: in this process); a progress bar
    on a terminal unless `quiet`."""
    scen.validate()
    if scen.controller != "dgpc" or scen.dgpc.placement != "slave":
        raise ValueError(f"scenario {scen.name!r}: teleop tune maps the DGPC on placement = 'slave' "
                         f"(got controller {scen.controller!r}, placement {scen.dgpc.placement!r})")
    grid.validate(scen)
    t0 = time.perf_counter()
    cpu0 = time.process_time() + _children_cpu()
    tunings = grid.tunings()
    pairs = [(t, m) for t in tunings for m in grid.mass_ratio]
    jobs, keys = [], []
    parts = [pairs[i : i + chunk] for i in range(0, len(pairs), chunk)]
    gains = [controller_gains(scen, [p[0] for p in part]) for part in parts]  # shared by every delay ratio
    for q in sorted(grid.delay_ratio, reverse=True):  # the largest matrices first: the workers end together
        for part, G in zip(parts, gains, strict=True):
            jobs.append((scen, G, [p[1] for p in part], q))
            keys.append((q, part))
    outs = _run_jobs(jobs, [len(part) for _, part in keys], workers, quiet)
    F_h = scen.force(np.arange(scen.steps) * scen.Ts)
    floors = {q: float(_rms(floor_error(scen, F_h, round(q * scen.dgpc.d)))) for q in grid.delay_ratio}
    floors1 = {q: float(_rms(floor_error(scen, F_h, round(q * scen.dgpc.d) + 1))) for q in grid.delay_ratio}
    rows = []
    for (q, part), out in zip(keys, outs, strict=True):
        for i, ((hw, hp, hu, r), m) in enumerate(part):
            row = {"Hw": hw, "Hp": hp, "Hu": hu, "R": r, "delay_ratio": q, "mass_ratio": m}
            row.update({k: float(v[i]) for k, v in out.items()})
            row["floor_rms_m"] = floors[q]
            row["floor_ratio"] = row["rms_error_m"] / floors[q]
            row["floor_d1_rms_m"] = floors1[q]
            row["within_limits"] = _within(scen, row)
            row["paper"] = next((name for name, t in PAPER_TUNINGS.items() if t == (hw, hp, hu, r)), "")
            rows.append(row)
    seconds = time.perf_counter() - t0
    cpu = time.process_time() + _children_cpu() - cpu0
    return TuneResult(rows, len(rows), seconds, workers, grid, scen.name, scen.force.name, cpu)


def _children_cpu() -> float:
    """CPU seconds of the finished worker processes (the pool is joined before this is read)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _within(scen: Scenario, row: dict) -> bool:
    lim = scen.limits
    ok = row["spectral_radius"] < 1.0 and np.isfinite(row["max_abs_u_s_N"])
    if lim.u_max_N is not None:
        ok = ok and row["max_abs_u_s_N"] <= lim.u_max_N
    if lim.du_max_N_per_s is not None:
        ok = ok and row["max_abs_du_s_N"] <= lim.du_max_N_per_s * scen.Ts
    return bool(ok)


def best(rows: list[dict], delay_ratio: float = 1.0, mass_ratio: float = 1.0) -> dict | None:
    """The stable design within the limits with the least RMS / floor at one mismatch."""
    cands = [r for r in rows if r["delay_ratio"] == delay_ratio and r["mass_ratio"] == mass_ratio
             and r["within_limits"]]
    return min(cands, key=lambda r: r["floor_ratio"]) if cands else None


def best_robust(rows: list[dict]) -> dict | None:
    """The best nominal design (least RMS / floor at delay and mass ratio 1) among the tunings that are
    stable and within the limits at every mismatch of the grid; with its worst RMS / floor there."""
    by: dict[tuple, list[dict]] = {}
    for r in rows:
        by.setdefault((r["Hw"], r["Hp"], r["Hu"], r["R"]), []).append(r)
    robust = {k for k, rs in by.items() if all(x["within_limits"] for x in rs)}
    b = best([r for r in rows if (r["Hw"], r["Hp"], r["Hu"], r["R"]) in robust])
    if b is None:
        return None
    rs = by[(b["Hw"], b["Hp"], b["Hu"], b["R"])]
    return b | {"worst_spectral_radius": max(x["spectral_radius"] for x in rs),
                "worst_floor_ratio": max(x["floor_ratio"] for x in rs)}


CSV_FIELDS = ("Hw", "Hp", "Hu", "R", "delay_ratio", "mass_ratio", "spectral_radius", "rms_error_m", "floor_rms_m",
              "floor_ratio", "floor_d1_rms_m", "max_abs_u_s_N", "max_abs_du_s_N", "within_limits", "paper")


def write_csv(rows: list[dict], path: Path) -> None:
    with Path(path).open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]) for k in CSV_FIELDS})


def _maps(res: TuneResult, Hw: int, Hu: int, cell: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """Over (H_p, R) at (H_w, H_u): nominal RMS / floor, worst spectral radius over the mismatch grid,
    RMS / floor at one mismatch cell (delay ratio, mass ratio), and the cells that are unstable or
    over the limits (nominal, anywhere, at that cell)."""
    Rs, Hps = sorted(res.grid.R), sorted(res.grid.Hp)
    nom = np.full((len(Hps), len(Rs)), np.nan)
    rho = np.full_like(nom, np.nan)
    worst = np.full_like(nom, np.nan)
    bad_nom = np.zeros(nom.shape, bool)
    bad_all = np.zeros(nom.shape, bool)
    bad_cell = np.zeros(nom.shape, bool)
    for r in res.rows:
        if (r["Hw"], r["Hu"]) != (Hw, Hu):
            continue
        i, j = Hps.index(r["Hp"]), Rs.index(r["R"])
        if r["delay_ratio"] == 1.0 and r["mass_ratio"] == 1.0:
            nom[i, j] = r["floor_ratio"]
            bad_nom[i, j] = not r["within_limits"]
        if (r["delay_ratio"], r["mass_ratio"]) == cell:
            worst[i, j] = r["floor_ratio"]
            bad_cell[i, j] = not r["within_limits"]
        rho[i, j] = np.nanmax([rho[i, j], r["spectral_radius"]])
        bad_all[i, j] |= not r["within_limits"]
    return nom, rho, worst, bad_nom, bad_all, bad_cell


def _panel(fig: Figure, ax: Axes, Z: np.ndarray, bad: np.ndarray, title: str, norm: Normalize, cmap: str, *,
           Rs: list[float], Hps: list[int], pair: tuple[int, int], b: dict | None, nom: np.ndarray,
           fine: bool) -> None:
    """One map of the heatmap over (R, H_p): the values (three decimals if fine), hatched bad cells,
    the paper's tunings and b, the best nominal design of the grid; rows without a nominal value cut off."""
    from matplotlib.patches import Rectangle

    Hw, Hu = pair
    im = ax.imshow(np.clip(Z, norm.vmin, norm.vmax), origin="lower", aspect="auto", cmap=cmap, norm=norm)
    for i, j in zip(*np.nonzero(bad), strict=True):
        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="xx", edgecolor="0.3", lw=0))
    for i in range(len(Hps)):
        for j in range(len(Rs)):
            if np.isfinite(Z[i, j]):
                txt = f"{Z[i, j]:.3f}" if fine else (f"{Z[i, j]:.2f}" if Z[i, j] < 100 else ">99")
                ax.text(j, i, txt, ha="center", va="center", fontsize=5.5)
    for name, (hw, hp, hu, r) in PAPER_TUNINGS.items():
        if (hw, hu) == (Hw, Hu) and hp in Hps and r in Rs:
            x, y = Rs.index(r), Hps.index(hp)
            ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, fill=False, edgecolor="r", lw=1.8))
            ax.annotate(name, (x, y + 0.5), xytext=(0, 2), textcoords="offset points", ha="center",
                        va="bottom", fontsize=7, color="r")
    if b is not None and (b["Hw"], b["Hu"]) == (Hw, Hu):
        ax.plot(Rs.index(b["R"]), Hps.index(b["Hp"]), marker="*", ms=12, mfc="none", mec="k", mew=1.2)
    ax.set_xticks(range(len(Rs)), [f"{r:g}" for r in Rs], rotation=45)
    ax.set_yticks(range(len(Hps)), [str(h) for h in Hps])
    have = np.flatnonzero(np.isfinite(nom).any(axis=1))
    if have.size:
        ax.set_ylim(have[0] - 0.5, have[-1] + 0.5)
    ax.set_xlabel("R")
    ax.set_ylabel("$H_p$")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, shrink=0.85)


def heatmap(res: TuneResult, path: Path, pairs: list[tuple[int, int]]) -> None:
    """Per (H_w, H_u) of `pairs` a row of three maps over (R, H_p): RMS / floor at the nominal plant,
    the worst spectral radius over the mismatch grid, RMS / floor at one mismatch cell (paper-2's, delay
    x 2, when the grid has it; else the grid's largest delay ratio at mass ratio 1 or its first). The paper's
    tunings are marked (red squares), the best nominal design of the grid by a star; cells that are
    unstable or exceed the actuator limits are hatched."""
    import matplotlib as mpl
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm, TwoSlopeNorm
    from matplotlib.figure import Figure

    from ..views.figure import _STYLE

    Rs, Hps = sorted(res.grid.R), sorted(res.grid.Hp)
    b = best(res.rows)
    cells = {(r["delay_ratio"], r["mass_ratio"]) for r in res.rows}
    cell = (2.0, 1.0) if (2.0, 1.0) in cells else max(cells, key=lambda c: (c[1] == 1.0, c[0]))
    pairs = [p for p in dict.fromkeys(pairs) if any((r["Hw"], r["Hu"]) == p for r in res.rows)]
    if not pairs:
        raise ValueError("heatmap: none of the (Hw, Hu) pairs is in the grid")
    with mpl.rc_context(_STYLE | {"axes.grid": False}):
        fig = Figure(figsize=(15.0, 4.3 * len(pairs) + 0.6), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(len(pairs), 3, squeeze=False)
        for row, (Hw, Hu) in zip(axes, pairs, strict=True):
            nom, rho, worst, bad_nom, bad_all, bad_cell = _maps(res, Hw, Hu, cell)
            panels = ((nom, bad_nom, "RMS / floor, nominal plant", LogNorm(1.0, 10.0), "viridis_r"),
                      (rho, bad_all, "worst spectral radius, mismatch grid", TwoSlopeNorm(1.0, 0.95, 1.05),
                       "coolwarm"),
                      (worst, bad_cell, f"RMS / floor, delay x {cell[0]:g}, mass x {cell[1]:g}", LogNorm(1.0, 10.0),
                       "viridis_r"))
            for ax, (Z, bad, title, norm, cmap) in zip(row, panels, strict=True):
                _panel(fig, ax, Z, bad, f"{title} ($H_w$ = {Hw}, $H_u$ = {Hu})", norm, cmap, Rs=Rs, Hps=Hps,
                       pair=(Hw, Hu), b=b, nom=nom, fine=Z is rho)
        g = res.grid
        fig.suptitle(f"teleop tune: {res.scenario}, force '{res.force}', Q = 1, linear loop (limits off); mismatch "
                     f"grid: delay x {', '.join(f'{q:g}' for q in g.delay_ratio)}, slave mass (and damping) x "
                     f"{', '.join(f'{m:g}' for m in g.mass_ratio)}\nhatched: unstable or over the actuator limits "
                     "(nominal / anywhere on the grid / at that cell); red: the paper's tunings; star: best nominal")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, format="png", dpi=130)


def report(res: TuneResult) -> dict:
    b = best(res.rows)
    nominal_paper = {r["paper"]: r for r in res.rows if r["paper"] and r["delay_ratio"] == 1.0
                     and r["mass_ratio"] == 1.0}
    return {"scenario": res.scenario, "force": res.force, "designs": res.designs, "seconds": round(res.seconds, 3),
            "designs_per_s": round(res.designs_per_s, 1), "workers": res.workers,
            "cpu_seconds": round(res.cpu_seconds, 3), "designs_per_cpu_s": round(res.designs_per_cpu_s, 1),
            "load_average_1min": round(os.getloadavg()[0], 2), "grid": asdict(res.grid),
            "best_nominal": b, "best_robust": best_robust(res.rows), "paper_nominal": nominal_paper}


def main(scen: Scenario, grid: TuneGrid, out: Path, workers: int, force: str | None = None,
         quiet: bool = False) -> dict:
    if force is not None:
        scen = replace(scen, force=ForceProfile.named(force))
    res = run(scen, grid, workers, quiet=quiet)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(res.rows, out / "tune.csv")
    doc = report(res)
    pairs = [(5, 6)] + ([(doc["best_nominal"]["Hw"], doc["best_nominal"]["Hu"])] if doc["best_nominal"] else [])
    heatmap(res, out / "tune.png", pairs)
    (out / "tune.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc


__all__ = ["Gains", "TuneGrid", "TuneResult", "closed_loop_matrices", "controller_gains", "floor_error", "run",
           "simulate_batch", "true_plants"]
