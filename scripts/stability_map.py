"""Regenerate docs/figures/stability_map.png (and .csv): spectral radius of the closed loop against
true delay / design delay and true mass / model mass, both placements, paper-1 and paper-2 tunings.

    nice -n 10 .venv/bin/python scripts/stability_map.py --out docs/figures [--jobs 2] [--decompose]

--decompose also prints the table of docs/placement.md (which ingredient of the operator placement
makes it fragile: shared/core/placement.py).
"""

from __future__ import annotations

import argparse
import csv
import os
import time
from multiprocessing import Pool
from pathlib import Path

# one BLAS thread per worker: a 700-state eigvals takes 0.2 s so, and 8 s on a loaded 2-core machine
# with BLAS threads fighting the workers
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np
from teleop.shared.core.placement import (
    decomposition,
    filter_sweep,
    scenario_at,
    spectral_radius,
    variant_radius,
)
from teleop.shared.core.scenario import builtin
from teleop.shared.views.progress import progress

# 0.25 steps, and one sample each way around 1 (the operator placement's stable band is that narrow)
DELAY_RATIOS = np.array([0.5, 0.75, 0.95, 1.0, 1.05, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5])
MASS_RATIOS = np.arange(0.5, 1.5001, 0.1)
TUNINGS = ("paper-1", "paper-2")  # (5,10,6,0.25,1) and (5,10,6,1,1), both designed for h = 1 s
# "operator-aligned": an experiment, not a product option (shared/core/placement.py, OperatorVariant): the
# operator placement with e paired on the true round trip instead of the design's 2d
PLACEMENTS = ("slave", "operator", "operator-aligned")


def _point(args: tuple[str, str, float, float]) -> float:
    tuning, placement, dr, mr = args
    if placement == "operator-aligned":
        return variant_radius(scenario_at(builtin()[tuning], "operator", dr, mr), "aligned", "est")
    return spectral_radius(scenario_at(builtin()[tuning], placement, dr, mr))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/figures")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--decompose", action="store_true")
    ap.add_argument("--skip-map", action="store_true", help="only the --decompose tables")
    ap.add_argument("--quiet", action="store_true", help="no progress bar (it is drawn only when stderr is a terminal)")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if not a.skip_map:
        _map(out, a.jobs, a.quiet)
    if a.decompose:
        _decompose()
    return 0


def _map(out: Path, jobs: int, quiet: bool = False) -> None:
    pts = [(t, p, float(dr), float(mr)) for t in TUNINGS for p in PLACEMENTS for dr in DELAY_RATIOS for mr in MASS_RATIOS]
    t0 = time.perf_counter()
    with Pool(jobs) as pool:
        rho = np.array(list(progress(pool.imap(_point, pts, chunksize=4), total=len(pts), desc="stability map",
                                     quiet=quiet, unit="loop")))  # imap: in order, as map
    print(f"{len(pts)} closed loops in {time.perf_counter() - t0:.1f} s")
    with open(out / "stability_map.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["tuning", "placement", "delay_ratio", "mass_ratio", "spectral_radius"])
        for (t, p, dr, mr), r in zip(pts, rho, strict=True):
            w.writerow([t, p, f"{dr:.2f}", f"{mr:.2f}", f"{r:.6f}"])
    grid = rho.reshape(len(TUNINGS), len(PLACEMENTS), len(DELAY_RATIOS), len(MASS_RATIOS))
    for ti, t in enumerate(TUNINGS):
        for pi, p in enumerate(PLACEMENTS):
            g = grid[ti, pi]
            print(f"{t:8s} {p:9s} stable {int((g < 1).sum())}/{g.size}, rho in [{g.min():.4f}, {g.max():.4f}]")
    _plot(grid, out / "stability_map.png")


def _decompose() -> None:
    b = builtin()
    table = decomposition([b[n] for n in ("paper-1", "paper-2", "model-error-plus", "model-error-minus")])
    cols = list(next(iter(table.values())))
    print("| scenario | " + " | ".join(cols) + " |")
    for name, row in table.items():
        print(f"| {name} | " + " | ".join(f"{row[c]:.4f}" for c in cols) + " |")
    sweep = filter_sweep([b[n] for n in ("paper-2", "model-error-plus", "model-error-minus")])
    cs = list(next(iter(sweep.values())))
    print("| scenario (operator, e smoothed by C = 1 - c z^-1) | " + " | ".join(f"c = {c:g}" for c in cs) + " |")
    for name, row in sweep.items():
        print(f"| {name} | " + " | ".join(f"{row[c][0]:.4f}, {row[c][1]:.3f} m" for c in cs) + " |")


def _plot(grid: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    fig, axes = plt.subplots(len(TUNINGS), len(PLACEMENTS), figsize=(16, 8.5), sharex=True, sharey=True,
                             constrained_layout=True)
    norm = TwoSlopeNorm(vmin=0.97, vcenter=1.0, vmax=1.05)
    marks = {"paper-1": [(1.0, 1.0, "paper-1"), (1.0, 1.5, "model-error-plus"), (1.0, 0.5, "model-error-minus")],
             "paper-2": [(2.0, 1.0, "paper-2")]}
    for ti, t in enumerate(TUNINGS):
        for pi, p in enumerate(PLACEMENTS):
            ax = axes[ti, pi]
            g = np.clip(grid[ti, pi], 0.97, 1.05)
            im = ax.pcolormesh(MASS_RATIOS, DELAY_RATIOS, g, cmap="RdBu_r", norm=norm, shading="nearest")
            ax.contour(MASS_RATIOS, DELAY_RATIOS, grid[ti, pi], levels=[1.0], colors="k", linewidths=2)
            for dr, mr, label in marks[t]:
                ax.plot(mr, dr, "k*", ms=12)
                ax.annotate(label, (mr, dr), textcoords="offset points", xytext=(6, 6), fontsize=8)
            n_st = int((grid[ti, pi] < 1).sum())
            ax.set_title(f"{t} tuning, {p}: {n_st}/{grid[ti, pi].size} stable", fontsize=10)
            if ti == 1:
                ax.set_xlabel("true slave mass / model mass (damping scaled alike)")
            if pi == 0:
                ax.set_ylabel("true delay / design delay h (both ways)")
    fig.colorbar(im, ax=axes, label="spectral radius (black line: 1)", shrink=0.8)
    fig.suptitle("Closed-loop spectral radius, DGPC designed for h = 1 s and the nominal model")
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
