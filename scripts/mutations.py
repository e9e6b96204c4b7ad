"""Apply one-line wrong-maths mutations to shared/core/dgpc.py, one at a time, and show that a test fails.

    nice -n 10 .venv/bin/python scripts/mutations.py [--only NAME ...]

Each mutation is a textual patch of the working tree's file (it must match exactly once); the file
is restored byte for byte afterwards, also on Ctrl-C. Exit code 0 when every mutation made at least
one of its tests fail and the unmutated tree passed them all.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DGPC = "shared/core/dgpc.py"
T_MIN = "tests/test_dgpc.py::test_kopt_first_move_equals_numerical_minimiser"
T_RTWD = "tests/test_dgpc.py::test_rtwd_form_gives_the_same_control_sequence"
T_PL = "tests/test_placement.py"
T_PL_FAST = [f"{T_PL}::test_placements_give_the_same_traces_on_the_nominal_loop",
             f"{T_PL}::test_fe_reconstruction_9_10_against_state_space",
             f"{T_PL}::test_operator_error_is_the_2d_old_model_error"]

# name: (file, original text, mutated text, tests expected to catch it)
MUTATIONS: dict[str, tuple[str, str, str, list[str]]] = {
    # the four of issue 11
    "rtwd W = [0] (34)": (DGPC, "W = np.array([k.sum()])", "W = np.array([0.0])", [T_RTWD]),
    "cp_e = 0 (coupling ignores e)": (DGPC, "self.cp_e = np.full(nc, Ke)", "self.cp_e = np.zeros(nc)", [T_MIN]),
    "drop est_psi @ us (9)": (DGPC, "est = D.est_phi @ Xold + D.est_psi @ self.us", "est = D.est_phi @ Xold",
                              [*T_PL_FAST, T_MIN]),
    "drop + e in the slave free response (28)": (
        DGPC, "ys_free = D.Fs @ yhat[:3] + D.Hs * self.dwprev[0] + e",
        "ys_free = D.Fs @ yhat[:3] + D.Hs * self.dwprev[0]", [T_MIN]),
    # more
    "drop + e in the run-time map's I_2": (DGPC, 'Ys[:, off["e"]] = 1.0', 'Ys[:, off["e"]] = 0.0', [T_RTWD, T_MIN]),
    "operator e at index n, not n-2d": (DGPC, "e = x_s_old - self.yhat[2 * d]", "e = x_s_old - self.yhat[0]",
                                        [*T_PL_FAST, T_MIN]),
    "F_e index of the master input off by one": (
        DGPC, "self.fe_idx = np.clip(2 * d - np.arange(d + Hp), 0, None)",
        "self.fe_idx = np.clip(2 * d - 1 - np.arange(d + Hp), 0, None)", [T_MIN]),
    "drop H_s dw(n-1) in the reference's I_2": (
        DGPC, "ys_free = D.Fs @ yhat[:3] + D.Hs * self.dwprev[0] + e", "ys_free = D.Fs @ yhat[:3] + e", [T_MIN]),
    "coupling lag one sample late": (DGPC, "self.Cm = np.where(jj >= 1, hm[np.clip(jj - 1, 0, None)], 0.0)",
                                     "self.Cm = np.where(jj >= 2, hm[np.clip(jj - 2, 0, None)], 0.0)", [T_MIN]),
    "(9) state propagated one step short": (DGPC, "self.est_phi[i - 1] = ce @ powers[i]",
                                            "self.est_phi[i - 1] = ce @ powers[i - 1]",
                                            [*T_PL_FAST, T_MIN]),
    "R halved in K_opt (29)": (DGPC, "Rm = c.R * np.eye(Hu)", "Rm = 0.5 * c.R * np.eye(Hu)", [T_MIN]),
    "coupling F_e velocity term dropped": (DGPC, "ce = np.array([Ke, Be])\n        rows = np.empty((nc + 1, 2))",
                                           "ce = np.array([Ke, 0.0])\n        rows = np.empty((nc + 1, 2))", [T_MIN]),
}


def run_tests(tests: list[str]) -> tuple[int, str]:
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests]
    # no .pyc of a mutated file: one of the same size and second would be taken for the restored file
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env, check=False)
    out = p.stdout.splitlines()
    failed = [ln.split(" - ")[0].split("::", 1)[-1] for ln in out if ln.startswith(("FAILED", "ERROR"))]
    tail = [ln for ln in out if " passed" in ln or " failed" in ln][-1:]
    return p.returncode, "; ".join(tail + failed)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", help="names (substrings) of the mutations to run")
    a = ap.parse_args()
    chosen = {k: v for k, v in MUTATIONS.items() if not a.only or any(s in k for s in a.only)}
    all_tests = sorted({t for *_, ts in chosen.values() for t in ts})
    rc, summary = run_tests(all_tests)
    print(f"unmutated: rc={rc} {summary}", flush=True)
    if rc != 0:
        print("the unmutated tree does not pass: fix that first")
        return 1
    ok = True
    for name, (rel, old, new, tests) in chosen.items():
        path = ROOT / rel
        orig = path.read_bytes()
        text = orig.decode()
        if text.count(old) != 1:
            print(f"[{name}] patch does not match exactly once in {rel}: update the script")
            ok = False
            continue
        t0 = time.perf_counter()
        try:
            path.write_text(text.replace(old, new))
            rc, summary = run_tests(tests)
        finally:
            path.write_bytes(orig)
        caught = rc != 0
        ok &= caught
        print(f"[{name}] {'CAUGHT' if caught else 'NOT CAUGHT'} ({time.perf_counter() - t0:.0f} s): {summary}",
              flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
