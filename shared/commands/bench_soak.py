"""`teleop bench --soak`: long runs under loss and outages, sampled from outside (issue 23).

Each case is one `teleop run` (the channel with Bernoulli loss both ways and an outage of both
directions every `outage_every_s`); every `sample_s` this process reads, for `teleop run` itself and
each of its children (monitor, operator, channel, slave; the router is embedded in `teleop run`), the
resident memory, threads and open files from /proc, the sizes of the result files in parts/, and the
slave's clock bound from its last checkpoint. Printed per series: the first and last value, the slope
(least squares, per minute) and the range after the first minute, so growth shows whatever the noise;
then whether the results are complete and readable (summary.json, every part, the npz traces).

    teleop bench --soak [--minutes M]   paper-1 for M minutes (default 60) at 20 Hz, then lan-1khz for M / 6
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

CLI = [sys.executable, "-m", "teleop.shared.cli"]
SETTLE_S = 60.0  # slopes and ranges are taken after the first minute


def channel_toml(duration_s: float, loss: float, outage_every_s: float, outage_s: float) -> str:
    """Both directions: Bernoulli loss and outages of outage_s every outage_every_s (sender time)."""
    starts = np.arange(outage_every_s, duration_s - outage_s, outage_every_s) if outage_every_s > 0 else []
    outages = ", ".join(f"[{a:g}, {a + outage_s:g}]" for a in starts)
    sec = f'loss = {{kind = "bernoulli", p = {loss:g}}}\noutages = [{outages}]\n'
    return f"[ms]\n{sec}[sm]\n{sec}"


def _status(pid: int) -> dict[str, float]:
    out: dict[str, float] = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    out["rss_mb"] = int(line.split()[1]) / 1024
                elif line.startswith("Threads:"):
                    out["threads"] = int(line.split()[1])
        out["open_files"] = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return {}
    return out


def _children(pid: int) -> dict[str, int]:
    """The children of teleop run by role (their command line's role word)."""
    kids = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True, check=False).stdout.split()
    roles: dict[str, int] = {}
    for k in kids:
        try:
            argv = Path(f"/proc/{k}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [a.decode(errors="replace") for a in argv]
        role = next((w for w in words if w in ("monitor", "operator", "channel", "slave")), None)
        if role is not None:
            roles[role] = int(k)
    return roles


def _clock_bound(parts: Path) -> float | None:
    try:
        doc = json.loads((parts / "slave.json").read_text())
    except (OSError, ValueError):
        return None
    b = (doc.get("clock") or {}).get("bound")
    return float(b) if isinstance(b, (int, float)) else None


def _sample(t: float, run_pid: int, parts: Path, rows: list[dict]) -> None:
    kids = _children(run_pid)
    # "run" while teleop run's children live, then "summary" (teleop run alone, summarising)
    row: dict[str, Any] = {"t": t, "phase": "run" if kids else "summary", "procs": {"run": _status(run_pid)}}
    for role, pid in kids.items():
        row["procs"][role] = _status(pid)
    row["files_mb"] = {p.name: p.stat().st_size / 1e6 for p in parts.glob("*")
                       if p.is_file() and p.suffix in (".json", ".npz", ".rrd")}
    row["clock_bound_s"] = _clock_bound(parts)
    rows.append(row)


def _series(rows: list[dict], get: Any) -> dict[str, Any] | None:
    pts = [(r["t"], v) for r in rows if (v := get(r)) is not None]
    if len(pts) < 2:
        return None
    t, v = np.array(pts, dtype=float).T
    late = t >= min(SETTLE_S, t[-1] / 2)
    out: dict[str, Any] = {"first": float(v[0]), "last": float(v[-1]), "max": float(v.max())}
    if late.sum() >= 2 and np.ptp(t[late]) > 0:
        out["slope_per_min"] = float(np.polyfit(t[late] / 60.0, v[late], 1)[0])
        out["range_after_settle"] = float(np.ptp(v[late]))
        out["growth_after_settle"] = float(v[late].max() - v[late][0])  # above its value at the first minute
    return out


def summarise(rows: list[dict], until: float | None = None) -> dict[str, Any]:
    """Per process and field, per result file: first, last, max, slope per minute, range after SETTLE_S,
    over the run phase (the summary phase: run_rss_mb_while_summarising). until: the run's duration; later
    samples are its end (teleop run stopping its children: threads for that, measured +3), not the run."""
    rows = [r for r in rows if r.get("phase", "run") == "run" and (until is None or r["t"] <= until)]
    procs = sorted({p for r in rows for p in r["procs"]})
    out: dict[str, Any] = {"procs": {}, "files_mb": {}, "samples": len(rows)}
    for p in procs:
        out["procs"][p] = {f: _series(rows, lambda r, p=p, f=f: r["procs"].get(p, {}).get(f))
                           for f in ("rss_mb", "threads", "open_files")}
    for name in sorted({n for r in rows for n in r["files_mb"]}):
        out["files_mb"][name] = _series(rows, lambda r, n=name: r["files_mb"].get(n))
    out["clock_bound_s"] = _series(rows, lambda r: r["clock_bound_s"])
    return out


def _readable(out: Path) -> dict[str, Any]:
    """The results after the run: the summary's verdict and every part loads."""
    res: dict[str, Any] = {}
    try:
        s = json.loads((out / "summary.json").read_text())
        res["summary"] = {k: s.get(k) for k in ("partial", "missing", "max_abs_diff_vs_sim_m")}
    except (OSError, ValueError) as e:
        res["summary"] = {"error": str(e)}
    bad = []
    for p in sorted((out / "parts").glob("*.json")):
        try:
            json.loads(p.read_text())
        except ValueError:
            bad.append(p.name)
    for p in sorted((out / "parts").glob("*.npz")):
        try:
            with np.load(p) as z:
                _ = [z[k].shape for k in z.files]
        except Exception:  # noqa: BLE001 - reported, not raised
            bad.append(p.name)
    res["unreadable"] = bad
    res["recordings"] = sorted(p.name for p in out.glob("recording*.rrd"))
    return res


def soak_case(out: Path, scenario: str, minutes: float, loss: float = 0.1, outage_every_s: float = 180.0,
              outage_s: float = 5.0, sample_s: float = 10.0, extra: list[str] | None = None) -> dict[str, Any]:
    """One sampled `teleop run`; returns the series' summaries, the summary phase and the results."""
    out.mkdir(parents=True, exist_ok=True)
    duration = minutes * 60.0
    (out / "channel.toml").write_text(channel_toml(duration, loss, outage_every_s, outage_s))
    cmd = CLI + ["run", "--scenario", scenario, "--duration", f"{duration:g}", "--out", str(out / "run"),
                 "--overwrite", "--quiet", "--allow-hold", "--channel-config", str(out / "channel.toml"),
                 *(extra or [])]
    log = open(out / "run.log", "w")  # noqa: SIM115 - closed below, after the run
    p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    parts = out / "run" / "parts"
    rows: list[dict] = []
    t0 = time.monotonic()
    summary_rss = 0.0
    try:
        while p.poll() is None:
            t = time.monotonic() - t0
            if parts.exists():
                _sample(t, p.pid, parts, rows)
                if rows[-1]["phase"] == "summary" and t > 5:  # the children are gone: teleop run summarises
                    summary_rss = max(summary_rss, rows[-1]["procs"]["run"].get("rss_mb", 0.0))
            time.sleep(sample_s if t < duration else 1.0)
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()
        log.close()
    res = {"scenario": scenario, "minutes": minutes, "loss": loss, "outage_every_s": outage_every_s,
           "outage_s": outage_s, "exit": p.returncode, "wall_s": time.monotonic() - t0, **summarise(rows, duration),
           "run_rss_mb_while_summarising": summary_rss or None, "results": _readable(out / "run")}
    (out / "soak.json").write_text(json.dumps({"result": res, "rows": rows}, indent=1))
    return res


def run_soak(out: Path, minutes: float = 60.0, khz_minutes: float | None = None) -> dict[str, Any]:
    """paper-1 for `minutes` at 20 Hz, then lan-1khz for khz_minutes (default minutes / 6)."""
    khz = minutes / 6.0 if khz_minutes is None else khz_minutes
    every = max(60.0, min(180.0, minutes * 60.0 / 4))  # an outage every few minutes (a few per run)
    res = {"paper-1": soak_case(out / "paper-1", "paper-1", minutes, outage_every_s=every)}
    if khz > 0:
        res["lan-1khz"] = soak_case(out / "lan-1khz", "lan-1khz", khz, outage_every_s=max(60.0, every / 2))
    return res
