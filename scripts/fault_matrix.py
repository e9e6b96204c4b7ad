"""The distributed fault matrix of issue 7 ("Done when", second bullet): real processes over real
Zenoh on loopback, each fault injected into a running paper-1 session, every bound measured.

    .venv/bin/python scripts/fault_matrix.py --out out/fault-matrix        # the full matrix, 30 s runs
    .venv/bin/python scripts/fault_matrix.py --out DIR --only outage,gilbert_elliott

prints one table row per fault and writes DIR/fault_matrix.json (every number) and
DIR/fault_matrix.md (the table); each run's own folder (summary.json, parts/) is kept under DIR/runs/.

Faults (the issue's parameters): 30 % Bernoulli loss on both directions; Gilbert-Elliott bursts
(p_gb 0.011, p_bg 0.1, both directions) with seeds 1, 2, 3; a 5 s ms outage at 10 s; the channel
killed (-9) at 8 s and restarted 4 s later; the orchestrator (it hosts the router) killed; the slave
killed; the operator killed; the slave's wall clock stepped +2.5 s and -2.5 s (libfaketime); the ms
delay rising from 1 s to 2 s at sample 200 (a per-sample delay trace). `teleop run` stops the other
processes 0.1 s after the operator or the slave dies, before the survivor runs out of the samples
still in flight (h = 1 s), so what the survivor does on its own (the slave holds, the operator's
felt force fades) is measured in a second run of each kill with the processes started by hand
(tests/launch.py's layout: router, slave, operator --lead, channel), where the survivor runs on.
The slave under libfaketime: see CLOCK_SLAVE_ARGS. The outage keeps the issue's edges
on the tick grid (10 s = 200 Ts); the notes say when the channel's choice of the edge samples
differed from the offline model's (the same-faults difference is then not 0).

Columns: max |u_s| (N, and its ratio to the fault-free max of the same duration, 3.90 N for 30 s;
bound 1.5), max |du_s| per step, max |F_e felt|, envelope excess (how far x_s left the fault-free
[min, max] of x_s, bound 5 cm), hold latency (slave: periods from the last sample used to
hold_entered, from the event; bound max_conceal + 1 = 4; "vs fault": from the fault's own time,
the outage start + h or the kill), hold displacement (max |x_s - x_s(end of HOLD)| over the HOLD ticks
after the first HOLD_BRAKE_S of each hold, when the hold law has braked; bound 1 cm), time in each
supervisor state (slave, operator; T/C/H/R seconds), the same-faults difference
(max |x_s - teleop sim --channel-config, same seed|), orphans 2 s after the end, summary.json
written, every sample accounted for (identity_ok of both directions).

The fast variants of the same functions are tests/test_faults.py."""

from __future__ import annotations

import argparse
import contextlib
import functools
import itertools
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.runtime.procs import stop_process
from teleop.shared.views.progress import counter, note

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "teleop.shared.cli"]
SCENARIO = "paper-1"
TS = 0.05
H = 1.0              # paper-1's h, both directions
U_RATIO_MAX = 1.5    # max |u_s| <= 1.5 x the fault-free max
ENVELOPE_M = 0.05    # x_s within the fault-free envelope +- 5 cm
HOLD_DISP_M = 0.01   # slave displacement while holding, after the braking phase
HOLD_BRAKE_S = 2.0   # the braking phase: exp(-hold_omega t) with hold_omega = 2.5 rad/s is 0.7 % after 2 s
ORPHAN_WAIT_S = 2.0
STATE_NAMES = ("TRACKING", "CONCEALING", "HOLD", "RESUMING")
HOLD_CODE = 2
_HOLD_RE = re.compile(r"^(\w+): (\d+) samples missing \(last one at (?:tick (\d+)|none)\)")
_counter = itertools.count(1)
# Extra arguments of the slave under libfaketime. Every clock read of every thread of that process goes
# through libfaketime, and on this loaded 2-core machine it alone then misses deadlines by ~100 ms even
# without any step (measured 84-161 ms in 8 s runs, stalls spread over the run, none at the step).
# `--realtime` (SCHED_FIFO for every thread) removed them in 8 s runs (0.2 ms) but, in a 30 s run, one
# such slave hung at its start and stalled the other processes for 4.4 s (FIFO threads of one
# priority spinning on 2 cores), so it is not used: the stalls are reported, the step is judged on the
# ticks where it acts (period_errors).
CLOCK_SLAVE_ARGS: tuple[str, ...] = ()
STEP_WINDOW = (-1, 3)  # ticks around the one that saw the step: where a burst or a stall would start


def supervisor_cfg() -> Any:
    from teleop.shared.core.scenario import load

    return load(SCENARIO).supervisor


def max_conceal() -> int:
    return int(supervisor_cfg().max_conceal)


def unique_name(tag: str) -> str:
    """A session name no other process on this machine has (pgrep matches on it)."""
    return f"{tag}{os.getpid()}n{next(_counter)}"


@functools.cache
def reference(duration: float) -> dict[str, float]:
    """The fault-free offline run of the same duration: max |u_s|, the envelope of x_s."""
    from teleop.shared.core.scenario import load
    from teleop.shared.core.sim import simulate

    r = simulate(replace(load(SCENARIO), duration=duration), check=False, poles=False)
    t = r.traces
    return {"duration_s": duration, "max_abs_u_s_N": float(np.abs(t["u_s"]).max()),
            "max_abs_du_s_N": float(np.abs(np.diff(t["u_s"])).max()),
            "x_s_min_m": float(t["x_s"].min()), "x_s_max_m": float(t["x_s"].max())}


# ---- processes ------------------------------------------------------------------------------------

def pgrep(pattern: str) -> list[int]:
    r = subprocess.run(["pgrep", "-f", "--", pattern], capture_output=True, text=True, check=False)
    if r.returncode not in (0, 1):  # 1: nothing matched
        raise RuntimeError(f"pgrep failed: {r.stderr}")
    return [int(p) for p in r.stdout.split()]


def session_pids(name: str) -> list[int]:
    """Every process of the session `name` (teleop run and its children, or the roles started by hand)."""
    return [p for p in pgrep(f"--name {name}( |$)") if _alive(p)]


def role_pid(name: str, role: str) -> int:
    pids = [p for p in pgrep(f"teleop.shared.cli {role} .*--name {name}( |$)") if _alive(p)]
    if len(pids) != 1:
        raise RuntimeError(f"expected one {role} of session {name}, found {pids}")
    return pids[0]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def orphans_after(name: str, t_end: float, wait_s: float = ORPHAN_WAIT_S) -> list[str]:
    """The session's processes still there wait_s after t_end; each found one is killed (a failed
    check leaves nothing behind) and listed with its command line."""
    time.sleep(max(0.0, t_end + wait_s - time.time()))
    left = []
    for p in session_pids(name):
        with contextlib.suppress(OSError):
            left.append(f"{p}: " + Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:200])
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(p, signal.SIGKILL)
    return left


def read_epoch(parts: Path, procs: dict[str, subprocess.Popen], timeout: float = 90.0) -> float:
    """The run's start epoch (operator clock = this machine's clock), from the operator's first
    checkpoint (written one tick after the epoch); fails at once when one of procs exits before."""
    deadline = time.time() + timeout
    path = parts / "operator.json"
    while time.time() < deadline:
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            return float(json.loads(path.read_text())["epoch"])
        for role, proc in procs.items():
            if proc.poll() is not None:
                log = parts / f"{role}.log"
                tail = log.read_text(errors="replace")[-2000:] if log.exists() else ""
                raise RuntimeError(f"{role} exited ({proc.returncode}) before the run started:\n{tail}")
        time.sleep(0.05)
    raise RuntimeError(f"no epoch in {path} within {timeout} s")


def sleep_until(epoch: float, t_run: float) -> float:
    """Sleep until t_run seconds of run time; returns the run time reached."""
    time.sleep(max(0.0, epoch + t_run - time.time()))
    return time.time() - epoch


class TeleopRun:
    """`teleop run` in the background, its stdout/stderr captured."""

    def __init__(self, out: Path, name: str, duration: float, channel: Path | None = None, seed: int = 1,
                 extra: tuple[str, ...] = ()):
        self.out, self.name, self.duration = out, name, duration
        self.parts = out / "parts"
        cmd = CLI + ["run", "--scenario", SCENARIO, "--duration", str(duration), "--out", str(out), "--quiet",
                     "--name", name, "--seed", str(seed), *extra]
        if channel is not None:
            cmd += ["--channel-config", str(channel)]
        self.cmd = cmd
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[tuple[float, str]] = []
        self._stdout: list[str] = []
        self._threads = [threading.Thread(target=self._read, args=(self.p.stderr, True), daemon=True),
                         threading.Thread(target=self._read, args=(self.p.stdout, False), daemon=True)]
        for t in self._threads:
            t.start()
        self.rc: int | None = None
        self.t_end: float | None = None

    def _read(self, f: Any, err: bool) -> None:
        for line in f:
            if err:
                self.lines.append((time.time(), line.rstrip("\n")))
            else:
                self._stdout.append(line)

    def epoch(self) -> float:
        try:
            return read_epoch(self.parts, {"orchestrator": self.p})
        except RuntimeError as e:
            raise RuntimeError(f"{e}\n{self.stderr[-2000:]}") from None

    def pid(self, role: str) -> int:
        return role_pid(self.name, role)

    def wait(self, timeout: float | None = None) -> int:
        timeout = timeout if timeout is not None else self.duration + 150
        try:
            self.rc = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.rc = self.p.wait()
        self.t_end = time.time()
        for t in self._threads:
            t.join(5)
        return self.rc

    @property
    def stderr(self) -> str:
        return "\n".join(line for _, line in self.lines)

    @property
    def stdout(self) -> str:
        return "".join(self._stdout)


class HandRun:
    """Router, slave, operator (--lead) and channel started by hand, as on separate hosts
    (tests/launch.py's layout), so that a survivor runs on after a peer dies. prefix: a command
    prefix per role (faketime)."""

    ROLES = ("slave", "operator", "channel")

    def __init__(self, out: Path, name: str, duration: float, prefix: dict[str, list[str]] | None = None,
                 extra: dict[str, list[str]] | None = None, channel: Path | None = None, seed: int = 1):
        from teleop.shared.commands.orchestrate import free_port

        self.out, self.name, self.duration = out, name, duration
        self.parts = out / "parts"
        self.parts.mkdir(parents=True, exist_ok=True)
        prefix, extra = prefix or {}, extra or {}
        ep = f"tcp/127.0.0.1:{free_port()}"
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list[Any] = []
        self._start("router", CLI + ["router", "--listen", ep])
        deadline = time.time() + 30
        while "listening" not in (self.parts / "router.log").read_text():
            if self.procs["router"].poll() is not None or time.time() > deadline:
                self.stop()
                raise RuntimeError("router did not start: " + (self.parts / "router.log").read_text())
            time.sleep(0.1)
        common = ["--scenario", SCENARIO, "--name", name, "--out", str(self.parts), "--mode", "client",
                  "--connect", ep, "--recording-id", f"teleop-{name}", "--duration", str(duration)]
        if not any("--insecure" in x or "--sample-key" in x for x in extra.values()):
            from teleop.shared.core.auth import keygen  # sealed, as a deployment: one key file for the run

            key = self.parts / "sample.key"
            key.unlink(missing_ok=True)
            common += ["--sample-key", str(keygen(key))]
        for role in self.ROLES:
            cmd = prefix.get(role, []) + CLI + [role] + common + extra.get(role, [])
            if role == "operator":
                cmd += ["--lead"]
            if role == "channel":
                cmd += ["--seed", str(seed)] + (["--channel-config", str(channel)] if channel else [])
            self._start(role, cmd)
        self.rcs: dict[str, int | None] = {}
        self.t_end: float | None = None

    def _start(self, role: str, cmd: list[str]) -> None:
        log = open(self.parts / f"{role}.log", "w")  # noqa: SIM115 - closed in stop()
        self._logs.append(log)
        self.procs[role] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)

    def epoch(self) -> float:
        return read_epoch(self.parts, {r: self.procs[r] for r in self.ROLES})

    def kill(self, role: str) -> None:
        self.procs[role].send_signal(signal.SIGKILL)

    def wait(self, timeout: float | None = None) -> dict[str, int | None]:
        t_end = time.time() + (timeout if timeout is not None else self.duration + 120)
        for role in self.ROLES:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.procs[role].wait(max(1.0, t_end - time.time()))
        self.rcs = {r: self.procs[r].poll() for r in self.ROLES}
        self.t_end = time.time()
        return self.rcs

    def stop(self) -> None:
        """Our own processes only, by pid: the roles still running, then the router."""
        for role in (*self.ROLES, "router"):
            p = self.procs.get(role)
            if p is not None:
                stop_process(p, 10)
        for f in self._logs:
            f.close()

    def summarize(self) -> dict:
        from teleop.shared.commands.summary import assemble
        from teleop.shared.core.scenario import load

        return assemble(self.out, replace(load(SCENARIO), duration=self.duration), f"teleop-{self.name}")


# ---- channel configs ------------------------------------------------------------------------------

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def write_channel(path: Path, ms: dict | None = None, sm: dict | None = None) -> Path:
    """A channel config TOML (docs/channel.md); a direction left out is the scenario's delay."""
    lines = []
    for name, table in (("ms", ms), ("sm", sm)):
        table = dict(table) if table is not None else {"delay_s": H}
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


# ---- measurements ---------------------------------------------------------------------------------

def _load_npz(path: Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return None


def _load_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def hold_events(events: list[dict], role: str = "slave") -> list[dict]:
    """hold_entered events of one role, with their reason and the tick of the last sample used."""
    out = []
    for e in events or []:
        if e.get("role") != role or e.get("kind") != "hold_entered":
            continue
        m = _HOLD_RE.match(e.get("detail") or "")
        last = int(m.group(3)) if m and m.group(3) is not None else None
        out.append({"n": e.get("n"), "t_s": e.get("t_s"), "reason": m.group(1) if m else None,
                    "missing": int(m.group(2)) if m else None, "last_tick": last,
                    "latency_periods": (e["n"] - last) if last is not None and e.get("n") is not None else None,
                    "detail": e.get("detail")})
    return out


def hold_segments(state: np.ndarray) -> list[tuple[int, int]]:
    """[start, end] tick ranges (inclusive) of consecutive HOLD ticks."""
    hold = np.asarray(state) == HOLD_CODE
    segs, i, n = [], 0, len(hold)
    while i < n:
        if hold[i]:
            j = i
            while j + 1 < n and hold[j + 1]:
                j += 1
            segs.append((i, j))
            i = j + 1
        else:
            i += 1
    return segs


def hold_displacement(x_s: np.ndarray, state: np.ndarray, brake_s: float = HOLD_BRAKE_S) -> dict:
    """Per HOLD segment: the total displacement, and max |x_s - x_s(end of HOLD)| over its ticks
    after the first brake_s (None for holds shorter than that)."""
    segs = []
    skip = round(brake_s / TS)
    for a, b in hold_segments(state):
        x = x_s[a:b + 1]
        after = x[skip:]
        segs.append({"start": a, "end": b, "length_s": (b - a + 1) * TS,
                     "total_m": float(np.max(np.abs(x - x[0]))),
                     "after_brake_m": float(np.max(np.abs(after - x[-1]))) if len(after) else None})
    measured = [s["after_brake_m"] for s in segs if s["after_brake_m"] is not None]
    return {"segments": segs, "max_after_brake_m": max(measured) if measured else None,
            "max_total_m": max((s["total_m"] for s in segs), default=None)}


def felt_fade(op: dict[str, np.ndarray] | None, ramp_s: float) -> dict | None:
    """The operator's longest HOLD (a dead slave's or channel's): ticks from the last slave sample it
    used to felt_gain == 0."""
    if op is None or "felt_gain" not in op or "state" not in op:
        return None
    segs = hold_segments(op["state"])
    if not segs:
        return None
    a, _ = max(segs, key=lambda g: g[1] - g[0])
    have = np.flatnonzero(np.isfinite(op["sm_delay"][:a]))
    last = int(have[-1]) if len(have) else None
    zero = np.flatnonzero(op["felt_gain"][a:] <= 0.0)
    n_zero = a + int(zero[0]) if len(zero) else None
    return {"hold_start": a, "last_sample_tick": last, "gain_zero_tick": n_zero,
            "fade_from_last_sample_s": (n_zero - last) * TS if n_zero is not None and last is not None else None,
            "bound_s": ramp_s + (max_conceal() + 1) * TS}


def receiver_identity(parts: Path) -> dict[str, bool | None]:
    """Every tick's sample accounted for by the receiver itself: the ticks that took a sample
    (takes) = released + late + lost (ms at the slave, sm at the operator). Unlike the summary's
    identity it does not need the sender's count, which is its last checkpoint's when it was killed."""
    out: dict[str, bool | None] = {}
    for d, role, key in (("ms", "slave", "master_in"), ("sm", "operator", "feedback")):
        doc = _load_json(parts / f"{role}.json")
        rx = (doc or {}).get(key)
        out[d] = None if not rx else rx["takes"] == rx["taken_ok"] + rx["late"] + rx["lost"]
    return out


SLAVE_EXIT_HELD = 5  # slave/robot.py EXIT_HELD: it held because the measured delay exceeded h (a verdict)


def survivors_ok(logs: dict[str, Path], rcs: dict[str, int | None], killed: set[str]) -> dict:
    """No crash of the survivors: each one's exit code is 0 (done), 130 (stopped by the
    orchestrator's stop message) or, for the slave, SLAVE_EXIT_HELD (it ran to the end and says it held
    for delay beyond h), and no Python traceback in its log. "held" lists the roles that said so."""
    bad, held = {}, []
    for role, rc in rcs.items():
        if role in killed:
            continue
        text = logs[role].read_text(errors="replace") if logs.get(role) and logs[role].exists() else ""
        if role == "slave" and rc == SLAVE_EXIT_HELD:
            held.append(role)
        elif rc not in (0, 130) or "Traceback" in text:
            bad[role] = {"rc": rc, "log_tail": text[-1500:]}
    return {"ok": not bad, "bad": bad, "held": held}


def same_inputs(parts: Path, duration: float) -> dict[str, int | None] | None:
    """Did both ends miss exactly the samples the offline model (teleop sim --channel-config, same
    seed) misses? Per direction the first tick where they differ (None: identical), from the
    traces' `concealed` (the sample of that tick was not there). None without a seeded impairment
    config. Only when both are None must the same-faults difference be 0: a sample made late by a
    scheduling stall, or an outage edge that falls on a sample's stamp, is an input the model lacks."""
    from teleop.shared.core.impairments import ImpairmentConfig
    from teleop.shared.core.scenario import load
    from teleop.shared.core.sim import simulate

    ch = _load_json(parts / "channel.json")
    sl, op = _load_npz(parts / "slave.npz"), _load_npz(parts / "operator.npz")
    if not ch or "config" not in ch or sl is None or op is None:
        return None
    cfg = {d: ImpairmentConfig.from_dict(ch["config"][d]) for d in ("ms", "sm")}
    if all(c == ImpairmentConfig(delay_s=c.delay_s) for c in cfg.values()):
        return None
    r = simulate(replace(load(SCENARIO), duration=duration), check=False, channel=cfg, seed=int(ch["seed"]),
                 poles=False)
    out: dict[str, int | None] = {}
    for d, mine, theirs in (("ms", sl["concealed"], r.traces["concealed"]), ("sm", op["concealed"],
                                                                              r.traces["op_concealed"])):
        n = min(len(mine), len(theirs))
        diff = np.flatnonzero(np.asarray(mine[:n], bool) != np.asarray(theirs[:n], bool))
        out[d] = int(diff[0]) if len(diff) else None
    return out


def measure(out: Path, duration: float, *, rcs: dict[str, int | None], killed: set[str] = frozenset(),
            orphans: list[str], fault_tick: float | None = None, summary: dict | None = None) -> dict:
    """Every number of one row. fault_tick: the slave tick from which a hold is expected (outage
    start + h, or a kill), for the latency of the first hold entered from then on."""
    ref = reference(duration)
    cfg = supervisor_cfg()
    parts = out / "parts"
    s = summary if summary is not None else _load_json(out / "summary.json")
    sl = _load_npz(parts / "slave.npz")
    op = _load_npz(parts / "operator.npz")
    m: dict[str, Any] = {"reference": ref, "summary_written": (out / "summary.json").exists(), "orphans": orphans}
    m["survivors"] = survivors_ok({r: parts / f"{r}.log" for r in rcs}, rcs, set(killed))
    m["rcs"] = rcs
    if s is not None:
        m["partial"] = s.get("partial")
        m["identity_ok"] = {d: (s.get(d) or {}).get("identity_ok") for d in ("ms", "sm")}
        m["counts"] = {d: {k: (s.get(d) or {}).get(k) for k in ("sent", "consumed", "released", "late", "lost")}
                       for d in ("ms", "sm")}
        m["max_abs_u_s_N"] = s.get("max_abs_u_s_N")
        m["max_abs_du_s_N"] = s.get("max_abs_du_s_N")
        m["max_abs_F_e_felt_N"] = s.get("max_abs_F_e_felt_N")
        m["same_faults_diff_m"] = s.get("max_abs_diff_vs_sim_same_faults_m")
        if m["same_faults_diff_m"] is not None:
            m["same_inputs_first_diff_tick"] = same_inputs(parts, duration)
        m["diff_vs_sim_m"] = s.get("max_abs_diff_vs_sim_m")
        sup = s.get("supervisor") or {}
        m["time_in_state_s"] = {r: (sup.get(r) or {}).get("time_in_state_s") for r in ("slave", "operator")}
        m["holds"] = {r: (sup.get(r) or {}).get("holds") for r in ("slave", "operator")}
        events = s.get("events") or []
        m["events"] = events
        m["period_error_max_ms"] = {r: ((s.get("loops") or {}).get(r) or {}).get("period_error_ms", {}).get("max")
                                    for r in ("slave", "operator")}
        m["channel_forward_error_max_ms"] = {
            d: (((s.get(d) or {}).get("channel") or {}).get("forward_error_ms") or {}).get("max") for d in ("ms", "sm")}
    else:
        events = []
        m["partial"] = None
        m["identity_ok"] = {"ms": None, "sm": None}
    if m.get("max_abs_u_s_N") is not None:
        m["u_ratio"] = m["max_abs_u_s_N"] / ref["max_abs_u_s_N"]
    if sl is not None and len(sl.get("x_s", [])):
        x = sl["x_s"][np.isfinite(sl["x_s"])]
        m["x_s_range_m"] = [float(x.min()), float(x.max())]
        m["envelope_excess_m"] = float(max(0.0, x.max() - ref["x_s_max_m"], ref["x_s_min_m"] - x.min()))
        m["hold_disp"] = hold_displacement(sl["x_s"], sl["state"])
    holds = hold_events(events, "slave")
    m["slave_holds"] = holds
    lat = [h["latency_periods"] for h in holds if h["latency_periods"] is not None]
    m["hold_latency_periods"] = max(lat) if lat else None
    if fault_tick is not None:
        after = [h for h in holds if h["n"] is not None and h["n"] >= fault_tick - 1]
        m["fault_tick"] = fault_tick
        m["hold_latency_vs_fault_periods"] = (after[0]["n"] - fault_tick) if after else None
    m["hold_latency_bound_periods"] = max_conceal() + 1
    m["operator_holds"] = hold_events(events, "operator")
    m["receiver_identity_ok"] = receiver_identity(parts)
    m["felt_fade"] = felt_fade(op, cfg.felt_ramp_s)
    return m


# ---- the faults -----------------------------------------------------------------------------------

def _run_teleop(work: Path, tag: str, duration: float, channel: Path | None = None, seed: int = 1,
                extra: tuple[str, ...] = (), action: Any = None) -> tuple[TeleopRun, dict]:
    """One `teleop run`; action(run, epoch) -> dict of fault facts, called once the run is going."""
    name = unique_name(tag)
    run = TeleopRun(work / name, name, duration, channel, seed, extra)
    facts: dict[str, Any] = {"name": name, "out": str(run.out)}
    try:
        if action is not None:
            facts.update(action(run, run.epoch()) or {})
    finally:
        rc = run.wait()
    facts["rc"] = rc
    facts["orch"] = _load_json(run.parts / "orchestrator.json")
    facts["orphans"] = orphans_after(name, run.t_end or time.time())
    return run, facts


def _child_rcs(facts: dict) -> dict[str, int | None]:
    orch = facts.get("orch") or {}
    return {c["name"]: c["rc"] for c in orch.get("children", [])}


def _row(fault: str, params: dict, out: Path, duration: float, facts: dict, **kw: Any) -> dict:
    m = measure(out, duration, rcs=kw.pop("rcs"), orphans=facts.get("orphans", []), **kw)
    return {"fault": fault, "params": params, "duration_s": duration, "facts": facts, "metrics": m}


def fault_loss(work: Path, duration: float = 30.0, p: float = 0.3, seed: int = 1) -> dict:
    loss = {"kind": "bernoulli", "p": p}
    cfg = write_channel(work / f"bernoulli-{p}-{seed}.toml", {"delay_s": H, "loss": loss}, {"delay_s": H, "loss": loss})
    run, facts = _run_teleop(work, "bern", duration, cfg, seed)
    return _row("bernoulli", {"p": p, "seed": seed, "directions": "ms+sm"}, run.out, duration, facts,
                rcs=_child_rcs(facts))


def fault_gilbert(work: Path, duration: float = 30.0, seed: int = 1, p_gb: float = 0.011, p_bg: float = 0.1) -> dict:
    loss = {"kind": "gilbert_elliott", "p_gb": p_gb, "p_bg": p_bg}
    cfg = write_channel(work / f"ge-{seed}.toml", {"delay_s": H, "loss": loss}, {"delay_s": H, "loss": loss})
    run, facts = _run_teleop(work, "ge", duration, cfg, seed)
    return _row("gilbert_elliott", {"p_gb": p_gb, "p_bg": p_bg, "seed": seed, "directions": "ms+sm"}, run.out,
                duration, facts, rcs=_child_rcs(facts))


def fault_outage(work: Path, duration: float = 30.0, start: float = 10.0, length: float = 5.0) -> dict:
    cfg = write_channel(work / f"outage-{start}-{length}.toml",
                        {"delay_s": H, "outages": [[start, start + length]]}, {"delay_s": H})
    run, facts = _run_teleop(work, "outage", duration, cfg)
    # sample k is stamped during tick k - 1, a little after (k - 1) Ts: the last one sent before the
    # outage is k = ceil(start / Ts), used at tick k + d. The channel compares the stamp with the start
    # time as it estimates it in the sender's clock; an edge on the tick grid (start = 10.0 s = 200 Ts)
    # is then within a fraction of a millisecond of the stamp of its sample, on either side.
    d = round(H / TS)
    k_last = math.ceil(start / TS - 1e-9)
    ch = (_load_json(run.parts / "channel.json") or {}).get("directions", {}).get("ms", {})
    dropped = sorted(ch.get("dropped_k", []))
    facts["nominal_dropped_k"] = [k_last + 1, math.ceil((start + length) / TS - 1e-9)]
    facts["channel_dropped_k"] = [dropped[0], dropped[-1]] if dropped else None
    return _row("ms_outage", {"start_s": start, "length_s": length}, run.out, duration, facts,
                rcs=_child_rcs(facts), fault_tick=k_last + d)


def fault_channel_kill(work: Path, duration: float = 30.0, at: float = 8.0, restart_after: float = 4.0) -> dict:
    def action(run: TeleopRun, epoch: float) -> dict:
        sleep_until(epoch, at - 0.5)
        pid = run.pid("channel")
        t = sleep_until(epoch, at)
        os.kill(pid, signal.SIGKILL)
        return {"killed_pid": pid, "t_kill_s": t}

    run, facts = _run_teleop(work, "chk", duration, extra=("--restart-channel-after", str(restart_after)),
                             action=action)
    rcs = _child_rcs(facts)
    return _row("channel_kill", {"at_s": at, "restart_after_s": restart_after}, run.out, duration, facts,
                rcs={k: v for k, v in rcs.items() if k != "channel"}, killed={"channel"},
                fault_tick=facts["t_kill_s"] / TS)


def fault_peer_kill(work: Path, role: str, duration: float = 30.0, at: float = 10.0) -> dict:
    """`teleop run`, the operator or the slave killed -9: reported, the others stopped, partial summary."""
    def action(run: TeleopRun, epoch: float) -> dict:
        sleep_until(epoch, at - 0.5)
        pid = run.pid(role)
        t = sleep_until(epoch, at)
        os.kill(pid, signal.SIGKILL)
        return {"killed_pid": pid, "t_kill_s": t, "t_kill_wall": time.time()}

    run, facts = _run_teleop(work, f"k{role[:2]}", duration, action=action)
    died = [(t, line) for t, line in run.lines if f"{role} died" in line]
    facts["report_latency_s"] = died[0][0] - facts["t_kill_wall"] if died else None
    facts["report_line"] = died[0][1] if died else None
    return _row(f"{role}_kill", {"at_s": at, "by": "teleop run"}, run.out, duration, facts,
                rcs=_child_rcs(facts), killed={role})


def fault_peer_kill_by_hand(work: Path, role: str, duration: float = 30.0, at: float = 10.0) -> dict:
    """The processes started by hand, the operator or the slave killed -9: the survivor runs on
    alone (the slave holds; the operator's felt force fades to 0)."""
    name = unique_name(f"h{role[:2]}")
    run = HandRun(work / name, name, duration)
    facts: dict[str, Any] = {"name": name, "out": str(run.out)}
    try:
        epoch = run.epoch()
        t = sleep_until(epoch, at)
        run.kill(role)
        facts["t_kill_s"] = t
        rcs = run.wait()
    finally:
        run.stop()
    facts["rcs"] = rcs
    facts["orphans"] = orphans_after(name, run.t_end or time.time())
    s = run.summarize()
    # the survivor's last sample from the dead peer was sent before the kill and is used h later
    return _row(f"{role}_kill_survivor", {"at_s": at, "by": "hand"}, run.out, duration, facts,
                rcs=rcs, killed={role}, summary=s, fault_tick=(t + H) / TS)


def fault_orchestrator_kill(work: Path, duration: float = 30.0, at: float = 10.0) -> dict:
    """kill -9 of `teleop run` (it hosts the router): the children go within 2 s (PR_SET_PDEATHSIG),
    writing their results; `teleop summarize` assembles the summary afterwards."""
    kids: dict[str, int] = {}

    def action(run: TeleopRun, epoch: float) -> dict:
        sleep_until(epoch, at - 0.5)
        for r in ("operator", "slave", "channel"):
            kids[r] = run.pid(r)
        t = sleep_until(epoch, at)
        run.p.kill()
        t0 = time.time()
        while time.time() < t0 + 10 and any(_alive(p) for p in kids.values()):
            time.sleep(0.02)
        gone = time.time() - t0
        return {"t_kill_s": t, "children": dict(kids), "children_gone_s": gone,
                "left_after_2s": [r for r, p in kids.items() if _alive(p)]}

    run, facts = _run_teleop(work, "korch", duration, action=action)
    r = subprocess.run(CLI + ["summarize", "--out", str(run.out), "--scenario", SCENARIO, "--duration", str(duration),
                              "--recording-id", f"teleop-{facts['name']}"],
                       capture_output=True, text=True, timeout=180, check=False)
    facts["summarize_rc"] = r.returncode
    facts["summarize_err"] = r.stderr[-1500:]
    docs = {role: _load_json(run.parts / f"{role}.json") for role in ("operator", "slave", "channel")}
    facts["child_results"] = {role: {"partial": d.get("partial"), "steps": d.get("steps"),
                                     "signal": [e["detail"] for e in d.get("events", []) if e.get("kind") == "signal"]}
                              if d else None for role, d in docs.items()}
    rcs = {role: (0 if d and d.get("partial") is False else None) for role, d in docs.items()}  # not our children
    return _row("orchestrator_kill", {"at_s": at}, run.out, duration, facts, rcs=rcs)


def write_delay_trace(path: Path, switch_at: int, before: float, after: float, samples: int) -> Path:
    """One delay per line (docs/channel.md): sample seq uses line seq % len, so line i is sample i."""
    lines = ["delay_s"] + [repr(before)] * switch_at + [repr(after)] * (samples + 10 - switch_at)
    path.write_text("\n".join(lines) + "\n")
    return path


def fault_delay_beyond_h(work: Path, duration: float = 30.0, switch_at: int = 200, before: float = 1.0,
                         after: float = 2.0) -> dict:
    steps = round(duration / TS)
    trace = write_delay_trace(work / f"delays-{switch_at}.csv", switch_at, before, after, steps)
    cfg = write_channel(work / f"delay-{switch_at}.toml", {"trace_file": trace.name}, {"delay_s": H})
    run, facts = _run_teleop(work, "dly", duration, cfg)
    slave = _load_json(run.parts / "slave.json") or {}
    ev = slave.get("events", [])
    facts["delay_beyond_h_reported"] = any(
        e.get("kind") == "delay_beyond_h" or (e.get("kind") == "hold_entered" and "delay_beyond_h" in (e.get("detail") or ""))
        for e in ev)
    facts["slave_log_tail"] = (run.parts / "slave.log").read_text(errors="replace")[-1500:]
    facts["stderr"] = run.stderr[-1500:]
    rcs = _child_rcs(facts)
    # the first sample sent with the longer delay is k = switch_at (seq = k), due at tick k + d
    return _row("delay_beyond_h", {"switch_at_sample": switch_at, "before_s": before, "after_s": after},
                run.out, duration, facts, rcs={k: v for k, v in rcs.items() if k != "slave"},
                fault_tick=switch_at + round(H / TS) - 1)


def fault_clock_step(work: Path, duration: float = 30.0, at: float = 10.0, step: float = 2.5,
                     slave_args: tuple[str, ...] = ()) -> dict:
    """The slave's wall clock steps by `step` at `at` s (libfaketime; CLOCK_MONOTONIC real); the
    processes started by hand, the slave under faketime, with slave_args (e.g. --realtime)."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_clockstep import faketime_prefix, write_shift

    name = unique_name("clk")
    out = work / name
    out.mkdir(parents=True, exist_ok=True)
    rc_file = out / "faketime.rc"
    prefix = faketime_prefix(rc_file, no_cache=False)
    if prefix is None:
        raise RuntimeError("libfaketime is not installed (apt-get install faketime)")
    run = HandRun(out, name, duration, prefix={"slave": prefix}, extra={"slave": list(slave_args)})
    facts: dict[str, Any] = {"name": name, "out": str(out)}
    try:
        epoch = run.epoch()
        facts["t_step_s"] = sleep_until(epoch, at)
        write_shift(rc_file, f"{step:+g}")
        rcs = run.wait()
    finally:
        run.stop()
    facts["rcs"] = rcs
    facts["orphans"] = orphans_after(name, run.t_end or time.time())
    s = run.summarize()
    slave = _load_json(run.parts / "slave.json") or {}
    facts["slave_clock_events"] = [e for e in slave.get("events", []) if e.get("kind") in ("wall_clock_step", "clock_step")]
    op = _load_json(run.parts / "operator.json") or {}
    facts["operator_clock_events"] = [e for e in op.get("events", []) if e.get("kind") in ("wall_clock_step", "clock_step")]
    facts["slave_timing"] = slave.get("timing")
    facts.update(period_errors(run.parts / "slave.npz", facts["slave_clock_events"]))
    return _row("clock_step", {"at_s": at, "step_s": step}, out, duration, facts, rcs=rcs, summary=s)


def period_errors(npz: Path, clock_events: list[dict], after_s: float = 2.0) -> dict:
    """The slave's period error per tick (its trace, slave.npz): the largest in STEP_WINDOW around the tick
    that saw its wall clock step (a ticker on the wall clock would burst or stall from there: 2.5 s),
    the largest from that tick to after_s later, the largest of the whole run (which also holds what
    the machine's load does), and the tick of the step."""
    try:
        pe = np.asarray(np.load(npz)["period_error_ms"])
        steps = np.arange(len(pe))
    except Exception as e:  # noqa: BLE001 - reported, not fatal
        return {"period_error_error": repr(e)}
    seen = [e["n"] for e in clock_events if e.get("kind") == "wall_clock_step" and e.get("n") is not None]
    out: dict[str, Any] = {"step_tick": seen[0] if seen else None, "period_error_run_max_ms": float(pe.max()),
                           "period_error_run_max_tick": int(steps[int(np.argmax(pe))]),
                           "ticks_over_2Ts": [int(k) for k in steps[pe > 2e3 * TS]]}
    if seen:
        win = (steps >= seen[0] + STEP_WINDOW[0]) & (steps <= seen[0] + STEP_WINDOW[1])
        out["period_error_at_step_max_ms"] = float(pe[win].max()) if win.any() else None
        win = (steps >= seen[0]) & (steps <= seen[0] + round(after_s / TS))
        out["period_error_2s_after_step_max_ms"] = float(pe[win].max()) if win.any() else None
    return out


# ---- the matrix -----------------------------------------------------------------------------------

def matrix(work: Path, duration: float = 30.0) -> list[tuple[str, Any]]:
    """(label, thunk) of every row, the issue's parameters."""
    return [
        ("bernoulli 30 %", lambda: fault_loss(work, duration, 0.3, 1)),
        ("gilbert_elliott seed 1", lambda: fault_gilbert(work, duration, 1)),
        ("gilbert_elliott seed 2", lambda: fault_gilbert(work, duration, 2)),
        ("gilbert_elliott seed 3", lambda: fault_gilbert(work, duration, 3)),
        ("ms outage 5 s at 10 s", lambda: fault_outage(work, duration, 10.0, 5.0)),
        ("channel kill 8 s, restart 12 s", lambda: fault_channel_kill(work, duration, 8.0, 4.0)),
        ("orchestrator kill 10 s", lambda: fault_orchestrator_kill(work, duration, 10.0)),
        ("slave kill 10 s (teleop run)", lambda: fault_peer_kill(work, "slave", duration, 10.0)),
        ("slave kill 10 s (by hand)", lambda: fault_peer_kill_by_hand(work, "slave", duration, 10.0)),
        ("operator kill 10 s (teleop run)", lambda: fault_peer_kill(work, "operator", duration, 10.0)),
        ("operator kill 10 s (by hand)", lambda: fault_peer_kill_by_hand(work, "operator", duration, 10.0)),
        ("slave clock +2.5 s at 10 s", lambda: fault_clock_step(work, duration, 10.0, 2.5, CLOCK_SLAVE_ARGS)),
        ("slave clock -2.5 s at 10 s", lambda: fault_clock_step(work, duration, 10.0, -2.5, CLOCK_SLAVE_ARGS)),
        ("ms delay 1 -> 2 s at sample 200", lambda: fault_delay_beyond_h(work, duration, 200)),
    ]


def _f(v: Any, fmt: str = ".3g", unit: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    return f"{v:{fmt}}{unit}"


def _states(t: dict | None) -> str:
    if not t:
        return "-"
    return "/".join(f"{t.get(s, 0):.2f}" for s in STATE_NAMES)


COLUMNS = ("fault", "max|u_s| N (x ref)", "max|du_s| N", "max|F_e felt| N", "env. excess cm",
           "hold lat. (vs fault) Ts", "hold disp. mm", "slave T/C/H/R s", "operator T/C/H/R s",
           "same-faults m", "orphans", "summary", "identity", "exit")


def row_cells(label: str, r: dict) -> list[str]:
    m = r["metrics"]
    u = _f(m.get("max_abs_u_s_N"), ".2f") + (f" ({m['u_ratio']:.2f})" if m.get("u_ratio") is not None else "")
    exc = m.get("envelope_excess_m")
    lat = _f(m.get("hold_latency_periods"), "d")
    if m.get("hold_latency_vs_fault_periods") is not None:
        lat += f" ({m['hold_latency_vs_fault_periods']:.1f})"
    hd = (m.get("hold_disp") or {}).get("max_after_brake_m")
    ident = m.get("identity_ok") or {}
    ts = m.get("time_in_state_s") or {}
    rc = r["facts"].get("rc")
    exit_ = _f(rc, "d") if rc is not None else "rcs " + ",".join(f"{k}:{v}" for k, v in (m.get("rcs") or {}).items())
    return [label, u, _f(m.get("max_abs_du_s_N"), ".2f"), _f(m.get("max_abs_F_e_felt_N"), ".3f"),
            _f(None if exc is None else exc * 100, ".2f"), lat, _f(None if hd is None else hd * 1e3, ".2f"),
            _states(ts.get("slave")), _states(ts.get("operator")), _f(m.get("same_faults_diff_m"), ".2g"),
            str(len(m.get("orphans") or [])), _f(m.get("summary_written")),
            "/".join(_f(ident.get(d)) for d in ("ms", "sm")), exit_]


def table(rows: list[tuple[str, dict]]) -> str:
    cells = [list(COLUMNS)] + [row_cells(label, r) for label, r in rows]
    lines = ["| " + " | ".join(c) + " |" for c in cells]
    lines.insert(1, "|" + "|".join("---" for _ in COLUMNS) + "|")
    return "\n".join(lines)


def notes(rows: list[tuple[str, dict]]) -> list[str]:
    """The facts a table cell cannot hold: bounds missed, kill reports, the survivors' fades."""
    out = []
    for label, r in rows:
        m, f = r["metrics"], r["facts"]
        bits = []
        if m.get("u_ratio") is not None and m["u_ratio"] > U_RATIO_MAX:
            bits.append(f"max |u_s| {m['u_ratio']:.2f} x the fault-free max (bound {U_RATIO_MAX})")
        if (m.get("envelope_excess_m") or 0) > ENVELOPE_M:
            bits.append(f"x_s left the envelope by {m['envelope_excess_m'] * 100:.1f} cm")
        if (m.get("hold_latency_periods") or 0) > m["hold_latency_bound_periods"]:
            bits.append(f"hold entered {m['hold_latency_periods']} periods after the last sample")
        hd = (m.get("hold_disp") or {}).get("max_after_brake_m")
        if hd is not None and hd > HOLD_DISP_M:
            bits.append(f"hold displacement after braking {hd * 1e3:.1f} mm")
        pe = {k: v for k, v in (m.get("period_error_max_ms") or {}).items() if v is not None}
        fe = {k: v for k, v in (m.get("channel_forward_error_max_ms") or {}).items() if v is not None}
        if any(v > 2e3 * TS for v in pe.values()) or any(v > 1e3 * TS for v in fe.values()):
            late = {d: (m.get("counts") or {}).get(d, {}).get("late") for d in ("ms", "sm")}
            bits.append("scheduling stalls on this machine: period error max " +
                        ", ".join(f"{k} {v:.0f} ms" for k, v in pe.items()) + "; channel forwarded up to " +
                        ", ".join(f"{k} {v:.0f} ms" for k, v in fe.items()) + f" late; late samples {late}")
        if m["survivors"].get("held"):
            late = {d: (m.get("counts") or {}).get(d, {}).get("late") for d in ("ms", "sm")}
            bits.append(f"the slave exited {SLAVE_EXIT_HELD} (held for delay beyond h; late samples {late})")
        if not m["survivors"]["ok"]:
            bad = m["survivors"]["bad"]
            bits.append("survivor failed: " + (bad if isinstance(bad, str) else "; ".join(
                f"{role} exit {b['rc']} ({(b['log_tail'].strip().splitlines() or [''])[-1][:160]})"
                for role, b in bad.items())))
        if f.get("report_latency_s") is not None:
            bits.append(f"reported {f['report_latency_s'] * 1e3:.0f} ms after the kill")
        if f.get("children_gone_s") is not None:
            bits.append(f"children gone {f['children_gone_s']:.2f} s after the kill; summarize rc "
                        f"{f.get('summarize_rc')}")
        fade = m.get("felt_fade")
        if fade and fade.get("fade_from_last_sample_s") is not None and "kill" in r["fault"]:
            bits.append(f"operator felt_gain 0 {fade['fade_from_last_sample_s']:.2f} s after its last slave sample "
                        f"(bound {fade['bound_s']:.2f} s)")
        si = m.get("same_inputs_first_diff_tick")
        if si and any(v is not None for v in si.values()):
            bits.append("missing samples differ from the offline model's from tick " +
                        ", ".join(f"{d} {v}" for d, v in si.items() if v is not None) +
                        " (so the same-faults difference need not be 0)")
        if f.get("channel_dropped_k") is not None and f["channel_dropped_k"] != f.get("nominal_dropped_k"):
            bits.append(f"the channel dropped k {f['channel_dropped_k'][0]}..{f['channel_dropped_k'][1]}, the offline "
                        f"model (teleop sim) k {f['nominal_dropped_k'][0]}..{f['nominal_dropped_k'][1]}: an outage edge on "
                        f"the tick grid falls on the sample stamps (same-faults diff {_f(m.get('same_faults_diff_m'), '.2g')} m)")
        if "delay_beyond_h_reported" in f:
            bits.append(f"delay_beyond_h reported: {f['delay_beyond_h_reported']}; teleop run exit {f.get('rc')}")
        if r["fault"] == "clock_step":
            ev = [(e["kind"], e["detail"], e.get("t_s")) for e in f.get("slave_clock_events", [])]
            bits.append(f"slave period error: at the step {_f(f.get('period_error_at_step_max_ms'), '.1f')} ms, "
                        f"2 s after it {_f(f.get('period_error_2s_after_step_max_ms'), '.1f')} ms, whole run "
                        f"{_f((m.get('period_error_max_ms') or {}).get('slave'), '.1f')} ms; diff vs sim "
                        f"{_f(m.get('diff_vs_sim_m'), '.2g')} m; slave events {ev}")
        if bits:
            out.append(f"- {label}: " + "; ".join(bits))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/fault-matrix"), help="folder for the table, JSON and runs")
    p.add_argument("--duration", type=float, default=30.0, help="seconds per run (the issue's: 30)")
    p.add_argument("--only", default=None, help="comma-separated substrings of the row labels to run")
    p.add_argument("--rerun", action="store_true",
                   help="with --only: run those rows again and keep the others from DIR/fault_matrix.json "
                        "(e.g. a row whose run the machine's load disturbed; see the notes)")
    p.add_argument("--quiet", action="store_true", help="no progress bar (it is drawn only when stderr is a terminal)")
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    work = a.out / "runs"
    work.mkdir(exist_ok=True)
    everything = matrix(work, a.duration)
    todo = everything
    if a.only:
        keys = [k.strip() for k in a.only.split(",") if k.strip()]
        todo = [(label, fn) for label, fn in todo if any(k in label for k in keys)]
    kept: dict[str, dict] = {}
    if a.rerun and (a.out / "fault_matrix.json").exists():
        kept = {x.pop("label"): x for x in json.loads((a.out / "fault_matrix.json").read_text())["rows"]}
    rows: list[tuple[str, dict]] = []
    t0 = time.time()
    ref = reference(a.duration)

    def save() -> list[tuple[str, dict]]:
        done = dict(rows)
        order = [(lb, done.get(lb, kept.get(lb))) for lb, _ in everything]
        out = [(lb, x) for lb, x in order if x is not None]
        (a.out / "fault_matrix.json").write_text(json.dumps(
            {"reference": ref, "rows": [{"label": lb, **x} for lb, x in out]}, indent=2, default=str) + "\n")
        return out

    bar = counter(len(todo), "fault matrix", quiet=a.quiet, unit="row")  # rows, their count and an ETA
    for label, fn in todo:
        t1 = time.time()
        note(f"[{time.time() - t0:6.0f} s] {label} ...")  # as print, and the bar stays on the last line
        try:
            r = fn()
        except Exception as e:  # noqa: BLE001 - one broken row must not cost the others
            r = {"fault": label, "params": {}, "facts": {"error": repr(e)}, "metrics": {
                "survivors": {"ok": False, "bad": repr(e)}, "hold_latency_bound_periods": max_conceal() + 1}}
        r["wall_s"] = time.time() - t1
        rows.append((label, r))
        save()
        bar.update(1)
    bar.close()
    rows = save()
    text = table(rows)
    extra = notes(rows)
    head = (f"paper-1, {a.duration:g} s runs; fault-free reference max |u_s| {ref['max_abs_u_s_N']:.2f} N, "
            f"x_s in [{ref['x_s_min_m']:.3f}, {ref['x_s_max_m']:.4f}] m; bounds: max |u_s| <= {U_RATIO_MAX} x ref, "
            f"envelope +- {ENVELOPE_M * 100:g} cm, hold latency <= {max_conceal() + 1} Ts, hold displacement "
            f"after {HOLD_BRAKE_S:g} s of braking <= {HOLD_DISP_M * 1e3:g} mm; states T/C/H/R = TRACKING/"
            f"CONCEALING/HOLD/RESUMING; this invocation {time.time() - t0:.0f} s")
    md = head + "\n\n" + text + ("\n\n" + "\n".join(extra) if extra else "") + "\n"
    (a.out / "fault_matrix.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
