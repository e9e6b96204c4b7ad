"""`teleop bench --scaling`: how the cost grows (issue 9, item 5).

1. CPU per process against the period: paper-1 (h = 1 s) at Ts = 50, 10 and 1 ms, its horizons and
   weight scaled to the same time spans as paper-1-1khz does (Hw, Hp, Hu = 0.25, 0.5, 0.3 s and
   R = 0.25 (50 ms / Ts)^6, docs/one-khz.md).
2. N concurrent sessions on one router (N = 1, 4, 8 at 20 Hz, paper-1): each session's operator,
   channel and slave started as separate processes, the way a deployment starts them (the operator
   leads), all connected as clients to one `teleop router`.

Each session is judged on its own summary.json (late, lost, missed deadlines, period error p99,
`max_abs_diff_vs_sim_m`); CPU is what each process reports for itself (getrusage), the router's from
/proc before it is stopped. JSON on stdout."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

from ..runtime.procs import stop_process

CLI = [sys.executable, "-m", "teleop.shared.cli"]


def _scenario_toml(Ts: float, duration: float, folder: Path) -> Path:
    """paper-1 at period Ts with paper-1-1khz's time-span scaling of the tuning."""
    r = 0.05 / Ts
    text = (f'base = "paper-1"\nname = "paper-1-ts{Ts * 1e3:g}ms"\nduration = {duration}\n'
            f"[dgpc]\nTs = {Ts}\nHw = {round(5 * r)}\nHp = {round(10 * r)}\nHu = {round(6 * r)}\n"
            f"R = {0.25 * r**6!r}\n")
    if Ts < 0.01:  # the supervisor counts missed periods: 20 ms as at 1 kHz (paper-1-1khz)
        text += "[supervisor]\nmax_conceal = 20\nresume_samples = 20\n"
    p = folder / f"ts{Ts * 1e3:g}ms.toml"
    p.write_text(text)
    return p


def _proc_cpu_s(pid: int) -> float | None:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


class _Procs:
    """The processes a benchmark started, with their logs (closed by stop)."""

    def __init__(self, env: dict[str, str]):
        self.env = env
        self.procs: list[tuple[str, subprocess.Popen]] = []
        self.logs: list[IO[str]] = []

    def start(self, tag: str, cmd: list[str], log: Path) -> subprocess.Popen:
        f = open(log, "w")  # noqa: SIM115 - closed in stop
        self.logs.append(f)
        p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=self.env)
        self.procs.append((tag, p))
        return p

    def stop(self) -> None:
        for _, p in self.procs:
            stop_process(p, 10)
        for f in self.logs:
            f.close()


def _wait_listening(router: subprocess.Popen, log: Path) -> None:
    deadline = time.time() + 30
    while "listening" not in log.read_text():
        if router.poll() is not None or time.time() > deadline:
            raise RuntimeError("router did not start: " + log.read_text())
        time.sleep(0.1)


def _session_row(s: dict[str, Any], rcs: dict[str, int], i: int) -> dict[str, Any]:
    """What the scaling digest needs of session i's summary."""
    ms, sm = s.get("ms") or {}, s.get("sm") or {}
    loops = s.get("loops") or {}
    return {
        "exit_codes": {r: rcs.get(f"{r}{i}") for r in ("operator", "channel", "slave")},
        "late": [ms.get("late"), sm.get("late")], "lost": [ms.get("lost"), sm.get("lost")],
        "max_abs_diff_vs_sim_m": s.get("max_abs_diff_vs_sim_m"),
        "period_error_p99_ms": {r: ((loops.get(r) or {}).get("period_error_ms") or {}).get("p99")
                                for r in ("operator", "slave")},
        "missed_deadlines": {r: (loops.get(r) or {}).get("missed_deadlines") for r in ("operator", "slave")},
        "cpu_s": {r: (s.get("cpu_s") or {}).get(r) for r in ("operator", "slave", "channel")},
    }


def run_sessions(n: int, scenario: str, duration: float, folder: Path, extra: list[str] | None = None,
                 timeout: float = 300.0) -> dict[str, Any]:
    """n sessions of `scenario` on one router; one dict per session from its summary."""
    from ..core.auth import keygen
    from ..core.scenario import load
    from .orchestrate import free_port
    from .summary import assemble

    ep = f"tcp/127.0.0.1:{free_port()}"
    folder.mkdir(parents=True, exist_ok=True)
    extra = list(extra or [])
    if "--insecure" not in extra and "--sample-key" not in extra:  # sealed, as a deployment runs
        extra += ["--sample-key", str(keygen(folder / "sample.key"))]
    env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    ps = _Procs(env)
    router_cpu = None
    try:
        router = ps.start("router", CLI + ["router", "--listen", ep], folder / "router.log")
        _wait_listening(router, folder / "router.log")
        for i in range(n):
            parts = folder / f"s{i}" / "parts"
            parts.mkdir(parents=True, exist_ok=True)
            common = ["--scenario", scenario, "--name", f"bench{i}", "--out", str(parts), "--mode", "client",
                      "--connect", ep, "--recording-id", f"bench-{i}", "--duration", str(duration), *extra]
            for role in ("slave", "channel", "operator"):
                ps.start(f"{role}{i}", CLI + [role, *common] + (["--lead"] if role == "operator" else []),
                         parts / f"{role}.log")
        t_end = time.time() + timeout
        rcs = {}
        for tag, p in ps.procs[1:]:
            rcs[tag] = p.wait(max(1.0, t_end - time.time()))
        router_cpu = _proc_cpu_s(router.pid)
    finally:
        ps.stop()
    scen = replace(load(scenario), duration=duration)
    sessions = [_session_row(assemble(folder / f"s{i}", scen, f"bench-{i}", channel=True), rcs, i)
                for i in range(n)]
    return {"sessions": sessions, "router_cpu_s": router_cpu, "duration_s": duration, "Ts_s": scen.Ts}


def _digest(res: dict[str, Any]) -> dict[str, Any]:
    ss = res["sessions"]
    steps = res["duration_s"] / res["Ts_s"]

    def per_period_us(role: str) -> float | None:
        v = [s["cpu_s"][role] for s in ss if s["cpu_s"][role] is not None]
        return round(1e6 * sum(v) / len(v) / steps, 1) if v else None

    def worst(key: str, role: str) -> float | None:
        v = [s[key][role] for s in ss if s[key][role] is not None]
        return max(v) if v else None

    diffs = [s["max_abs_diff_vs_sim_m"] for s in ss]
    return {
        "sessions": len(ss), "Ts_ms": res["Ts_s"] * 1e3, "duration_s": res["duration_s"],
        "late_total": sum(sum(x or 0 for x in s["late"]) for s in ss),
        "lost_total": sum(sum(x or 0 for x in s["lost"]) for s in ss),
        "all_exact": all(d == 0.0 for d in diffs), "max_abs_diff_vs_sim_m": max((d for d in diffs if d is not None),
                                                                                default=None),
        "missed_deadlines_max": {r: worst("missed_deadlines", r) for r in ("operator", "slave")},
        "period_error_p99_ms_max": {r: worst("period_error_p99_ms", r) for r in ("operator", "slave")},
        "cpu_us_per_period_mean": {r: per_period_us(r) for r in ("operator", "slave", "channel")},
        "cpu_fraction_per_process_mean": {r: (None if per_period_us(r) is None
                                              else round(per_period_us(r) / (res["Ts_s"] * 1e6), 4))
                                          for r in ("operator", "slave", "channel")},
        "router_cpu_s": res["router_cpu_s"],
        "exit_codes_nonzero": [s["exit_codes"] for s in ss if any(s["exit_codes"].values())],
    }


def run(periods: tuple[float, ...] = (0.05, 0.01, 0.001), sessions: tuple[int, ...] = (1, 4, 8),
        duration: float = 20.0, extra: list[str] | None = None, quiet: bool = False) -> dict[str, Any]:
    """One session at each period, then N concurrent 20 Hz sessions for each N; a bar counting the runs
    (and their seconds) on a terminal unless ``quiet`` (shared/views/progress.py)."""
    from ..views.progress import counter, note

    out: dict[str, Any] = {"load_average_at_start": os.getloadavg(), "cpus": os.cpu_count(),
                           "per_period": [], "per_sessions": []}
    with tempfile.TemporaryDirectory(prefix="teleop-bench-scaling-") as tmp, \
            counter(len(periods) + len(sessions), "teleop bench --scaling", quiet=quiet, unit="run") as bar:
        root = Path(tmp)
        for Ts in periods:
            scen = "paper-1" if Ts == 0.05 else str(_scenario_toml(Ts, duration, root))
            out["per_period"].append(_digest(run_sessions(1, scen, duration, root / f"ts{Ts}", extra)))
            note(json.dumps(out["per_period"][-1]))
            bar.update(1)
        for n in sessions:
            out["per_sessions"].append(_digest(run_sessions(n, "paper-1", duration, root / f"n{n}", extra)))
            note(json.dumps(out["per_sessions"][-1]))
            bar.update(1)
    out["load_average_at_end"] = os.getloadavg()
    return out
