"""deploy/README.md, run as written: the command blocks marked `<!-- runbook: host=H step=S [run=bg] -->`
are extracted and run on network namespaces, one per host of the guide, each host with its own
/etc/teleop and home folder:

    router host     192.0.2.10 -> tp-router 10.213.0.1 (router and channel)
    operator host   192.0.2.11 -> tp-op     10.213.0.2
    robot host      192.0.2.12 -> tp-slave  10.213.0.4
    monitoring host 192.0.2.13 -> tp-mon    10.213.0.5 (teleop monitor, teleop summarize; viewer certificate)

Section 1 (certificates, sample key, install) runs once; then three runs: plain TCP (step tcp),
mutual TLS + access control + sample key (step mtls), and step mtls with the operator's block replaced
by the faketime block of section 6 (step clockshift: its clock +2.5 s). In each run the `run=bg` blocks'
commands (one terminal each) start in reverse order of the guide, so the router comes last (the guide
says any order works); the monitor ends by itself after the run, then the results are collected over
Zenoh on the monitoring host (step <run>-results: `teleop summarize --session ... --connect ...`).

What the test changes in the guide's commands, and nothing else: the documentation addresses become
the namespaces' addresses; /etc/teleop, /var/lib/teleop and ~ become the host's folders under tmp_path;
/opt/teleop-dgpc becomes this checkout; `sudo ` is dropped (the test runs as root); and `--duration 8`
is appended to every `teleop operator|channel|slave|monitor` command (paper-1 for 8 s instead of 40 s:
CI time). Asserted per run: the summary collected over Zenoh is exact (`max_abs_diff_vs_sim_m` <= 1e-9,
every sample released, 0 late, 0 lost, 0 rejected), sealed, the clock offset right (+2.5 s when
shifted), the monitor's run.rrd written, one run id on the three hosts, and no run overwriting another.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
GUIDE = REPO / "deploy" / "README.md"
DURATION = 8.0
NAME = "lab1"
SHIFT = 2.5
# guide host -> (namespace host of deploy/netns, documentation address)
HOSTS = {"router": ("router", "192.0.2.10"), "operator": ("op", "192.0.2.11"), "robot": ("slave", "192.0.2.12"),
         "monitor": ("mon", "192.0.2.13")}
RUNS = {"tcp": ("tcp", {}), "mtls": ("mtls", {}), "clockshift": ("mtls", {"operator": "clockshift"})}
MARK = re.compile(r"^<!-- runbook: (?P<attrs>[^>]*?) -->\n```[a-z]*\n(?P<body>.*?)^```", re.MULTILINE | re.DOTALL)


@dataclass
class Block:
    host: str
    step: str
    bg: bool
    commands: list[str]


def guide_blocks(text: str | None = None) -> list[Block]:
    out = []
    for m in MARK.finditer(GUIDE.read_text() if text is None else text):
        attrs = dict(a.split("=", 1) for a in m.group("attrs").split())
        body = m.group("body").replace("\\\n", " ")
        cmds = [" ".join(line.split()) for line in body.splitlines() if line.strip() and not line.lstrip().startswith("#")]
        out.append(Block(attrs["host"], attrs["step"], attrs.get("run") == "bg", cmds))
    return out


def _adapt(cmd: str) -> str:
    return cmd


def localize(cmd: str, host: str, root: Path, ip: dict[str, str]) -> str:
    """The guide's command as it runs on `host` of the test bed (see the module docstring)."""
    cmd = cmd.removeprefix("sudo ").replace(" && sudo ", " && ")
    cmd = cmd.replace("/opt/teleop-dgpc", str(REPO))
    cmd = cmd.replace("/etc/teleop", str(root / host / "etc" / "teleop"))
    cmd = cmd.replace("/var/lib/teleop", str(root / host / "var" / "lib" / "teleop"))
    cmd = re.sub(r"\b192\.0\.2\.1[0-3]\b", lambda m: ip[m.group(0)], cmd)
    if re.search(r"\bteleop (operator|channel|slave|monitor)\b", cmd):
        cmd += f" --duration {DURATION:g}"
    return _adapt(cmd)


def _harness():
    import importlib.util

    spec = importlib.util.spec_from_file_location("netns_harness", REPO / "deploy" / "netns" / "harness.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_the_guide_marks_every_step_the_runbook_runs() -> None:
    blocks = guide_blocks()
    have = {(b.host, b.step) for b in blocks}
    for run, (step, override) in RUNS.items():
        for host in ("router", "robot", "monitor", "operator"):
            assert (host, override.get(host, step)) in have, (run, host)
        assert ("monitor", f"{step}-results") in have
    assert ("trusted", "certs") in have and ("all", "install") in have
    text = GUIDE.read_text()
    assert "<this repository>" not in text
    heads = re.findall(r"^## (\d+)\.", text, re.MULTILINE)
    assert heads == [str(i) for i in range(len(heads))], heads  # numbered once, in order
    assert "FAKETIME_DONT_FAKE_MONOTONIC=1 FAKETIME_FORCE_MONOTONIC_FIX=0 faketime" in next(
        "\n".join(b.commands) for b in blocks if b.step == "clockshift")


@pytest.fixture(scope="module")
def bed(tmp_path_factory: pytest.TempPathFactory):
    h = _harness()
    reason = h.unavailable_reason()
    if reason and os.geteuid() != 0:
        pytest.skip(f"the runbook test needs network namespaces: {reason} (CI runs as root)")
    if reason:  # root and still no namespaces: that is a broken test bed, not a reason to skip
        pytest.fail(f"the runbook test needs network namespaces: {reason}")
    if shutil.which("faketime") is None and shutil.which("apt-get"):
        subprocess.run(["apt-get", "install", "-y", "-q", "faketime"], capture_output=True, check=False)
    assert shutil.which("faketime"), "faketime is not installed (scripts/install-test-tools installs it)"
    with h.Topology(prefix=f"rb{os.getpid() % 10000}") as topo:
        yield topo, tmp_path_factory.mktemp("runbook")


class Hosts:
    def __init__(self, topo, root: Path) -> None:
        self.topo, self.root = topo, root
        self.ip = {doc: topo.ip(ns) for ns, doc in HOSTS.values()}
        self.procs: list[tuple[str, str, subprocess.Popen, Path]] = []
        self.logs: list[tuple[str, Path]] = []  # every command's output, in order
        for host in [*HOSTS, "trusted"]:
            (root / host / "home").mkdir(parents=True, exist_ok=True)
            (root / host / "logs").mkdir(exist_ok=True)

    def env(self, host: str) -> dict[str, str]:
        return dict(os.environ, HOME=str(self.root / host / "home"), PYTHONUNBUFFERED="1",
                    OPENBLAS_NUM_THREADS="1", PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")

    def argv(self, host: str, cmd: str) -> list[str]:
        sh = ["bash", "-c", localize(cmd, host, self.root, self.ip)]
        return sh if host == "trusted" else self.topo.argv(HOSTS[host][0], sh)

    def log(self, host: str, cmd: str) -> Path:
        prog = re.sub(r"\W+", "-", " ".join(w for w in cmd.split()[:6] if w.isidentifier() or w == "teleop"))[:40]
        self.logs.append((host, self.root / host / "logs" / f"{len(self.logs) + 1:02d}-{prog}.log"))
        return self.logs[-1][1]

    def run(self, host: str, cmd: str, timeout: float = 120) -> str:
        log = self.log(host, cmd)
        r = subprocess.run(self.argv(host, cmd), cwd=self.root / host / "home", env=self.env(host), text=True,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=timeout, check=False)
        log.write_text(r.stdout)
        assert r.returncode == 0, f"[{host}] {cmd}\nexit {r.returncode}:\n{r.stdout[-3000:]}\n{self.tails()}"
        return r.stdout

    def start(self, host: str, cmd: str) -> subprocess.Popen:
        log = self.log(host, cmd)
        with open(log, "w") as f:
            p = subprocess.Popen(self.argv(host, cmd), cwd=self.root / host / "home", env=self.env(host),
                                 stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append((host, cmd, p, log))
        return p

    def tails(self) -> str:
        return "\n".join(f"--- [{h}] {c[:100]} (rc {p.poll()})\n{log.read_text()[-1500:]}"
                         for h, c, p, log in self.procs)

    def stop_all(self) -> dict[str, int | None]:
        rcs = {}
        for host, cmd, p, _ in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for host, cmd, p, log in self.procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            rcs[f"{host}: {cmd[:60]}"] = p.returncode
        self.procs.clear()
        return rcs


def _one_run(hosts: Hosts, run: str, blocks: list[Block]) -> dict:
    step, override = RUNS[run]
    chosen = [b for b in blocks if b.host in HOSTS and b.step == override.get(b.host, step)]
    terminals = [(b.host, c) for b in chosen if b.bg for c in b.commands]
    assert [b for b in chosen if not b.bg] == [], "every process block of a run is a terminal (run=bg)"
    mon = hosts.root / "monitor" / "home"
    for stale in (mon / "run.rrd", mon / "lab1-results"):
        shutil.rmtree(stale, ignore_errors=True) if stale.is_dir() else stale.unlink(missing_ok=True)
    first_log = len(hosts.logs)
    t0 = time.monotonic()
    procs: dict[tuple[str, str], subprocess.Popen] = {}
    ends: dict[str, Path] = {}
    table = ""
    try:
        for host, cmd in reversed(terminals):  # any order: the router last
            role = cmd.split()[cmd.split().index("teleop") + 1]
            procs[(host, role)] = hosts.start(host, cmd)
            if role in ("operator", "channel", "slave"):
                ends[role] = hosts.procs[-1][3]
            time.sleep(0.2)
        # the run is over when operator, channel and slave have printed their end line ("run ID ended: ...")
        deadline = time.monotonic() + DURATION + 60
        while not all(" ended: " in log.read_text() for log in ends.values()):
            died = {k: p.returncode for k, p in procs.items() if p.poll() is not None}
            assert not died, f"{run}: ended before the run did {died}\n{hosts.tails()}"
            assert time.monotonic() < deadline, f"{run}: the run did not end\n{hosts.tails()}"
            time.sleep(0.2)
        t_run = time.monotonic() - t0
        for b in blocks:
            if b.host == "monitor" and b.step == f"{step}-results":
                for cmd in b.commands:
                    table = hosts.run("monitor", cmd)
        t_all = time.monotonic() - t0
        monitor = procs[("monitor", "monitor")]
        try:  # the guide: the monitor ends by itself after the run, its recording complete
            monitor.wait(max(1.0, 15.0 - (t_all - t_run)))
        except subprocess.TimeoutExpired:
            pytest.fail(f"{run}: the monitor did not end by itself within 15 s of the run's end (the processes "
                        f"serve their results; has their final telemetry, done, been sent?)\n{hosts.tails()}")
        assert monitor.returncode == 0, hosts.tails()
        died = {k: p.returncode for k, p in procs.items() if p.poll() not in (None, 0)}
        assert not died, f"{run}: exited with an error {died}\n{hosts.tails()}"
    finally:
        rcs = hosts.stop_all()
    s = json.loads((mon / "lab1-results" / "summary.json").read_text())
    logs = {f"{h}/{p.name}": p.read_text() for h, p in hosts.logs[first_log:]}
    return {"summary": s, "table": table, "t_run": t_run, "t_all": t_all, "rcs": rcs, "logs": logs,
            "rrd": mon / "run.rrd"}


def _latest_run_ids(root: Path) -> dict[str, str]:
    return {h: os.readlink(root / h / "home" / "teleop-runs" / "latest").rstrip("/").rsplit("/", 1)[-1]
            for h in ("router", "operator", "robot")}


def test_the_runbook_on_namespaces(bed) -> None:
    topo, root = bed
    blocks = guide_blocks()
    hosts = Hosts(topo, root)
    t0 = time.monotonic()
    for b in blocks:
        if b.step == "certs":
            for cmd in b.commands:
                hosts.run("trusted", cmd)
    for host in HOSTS:  # "copy teleop-certs/ to the host"
        shutil.copytree(root / "trusted" / "home" / "teleop-certs", root / host / "home" / "teleop-certs")
    for b in blocks:
        if b.step == "install":
            for host in (HOSTS if b.host == "all" else [b.host]):
                for cmd in b.commands:
                    hosts.run(host, cmd)
    print(f"\nrunbook: certificates, sample key and install on 4 hosts in {time.monotonic() - t0:.1f} s")
    seen_ids: list[str] = []
    for run in RUNS:
        r = _one_run(hosts, run, blocks)
        s = r["summary"]
        clock = s["clock"]["slave_to_operator"]
        print(f"runbook {run}: run {r['t_run']:.1f} s, collected {r['t_all']:.1f} s; "
              f"ms {s['ms']['released']}/{s['ms']['consumed']} late {s['ms']['late']} lost {s['ms']['lost']}, "
              f"sm {s['sm']['released']}/{s['sm']['consumed']} late {s['sm']['late']} lost {s['sm']['lost']}; "
              f"max_abs_diff_vs_sim_m {s['max_abs_diff_vs_sim_m']:.3g}; slave's estimate of the operator's clock "
              f"{clock['offset']:+.6f} s (bound {clock['bound'] * 1e3:.3f} ms); "
              f"run.rrd {r['rrd'].stat().st_size if r['rrd'].exists() else 0} bytes")
        for name, text in r["logs"].items():
            for line in text.splitlines():
                if line.startswith("teleop "):
                    print(f"  [{name}] {line}")
        for d in ("ms", "sm"):
            x = s[d]
            assert x["consumed"] > 100 and x["released"] == x["consumed"], (run, d, x)
            assert x["late"] == 0 and x["lost"] == 0 and x["rejected"] == 0, (run, d, x)
        assert s["max_abs_diff_vs_sim_m"] <= 1e-9, run
        assert abs(clock["offset"] - (SHIFT if run == "clockshift" else 0.0)) < 1e-3, (run, clock)
        # sealed: the distributed summary.json carries no "sealed" field (teleop run's does); the operator's
        # and the slave's journal start lines say it, and nothing was rejected (above)
        for role in ("operator", "slave"):
            start = [ln for text in r["logs"].values() for ln in text.splitlines()
                     if ln.startswith(f"teleop {role}: run ") and " of session " in ln]
            assert len(start) == 1 and start[0].endswith("; sealed"), (run, role, start)
        assert s.get("sealed", True) is True, run
        assert r["rrd"].exists() and r["rrd"].stat().st_size > 10_000, run
        ids = _latest_run_ids(root)
        assert len(set(ids.values())) == 1, ids
        (rid,) = set(ids.values())
        assert re.fullmatch(r"\d{8}-\d{6}-[0-9a-f]{8}", rid), rid
        assert rid not in seen_ids
        seen_ids.append(rid)
        for h in ("router", "operator", "robot"):  # earlier runs are still there, untouched
            for old in seen_ids:
                assert any((root / h / "home" / "teleop-runs" / old).glob("*.json")), (h, old)
    print(f"runbook: run ids {seen_ids}; total {time.monotonic() - t0:.1f} s")


class _Loopback:
    """Hosts without namespaces, for a check that needs no network."""

    def argv(self, ns: str, cmd: list[str]) -> list[str]:
        return list(cmd)

    def ip(self, ns: str) -> str:
        return "127.0.0.1"


def test_a_host_an_hour_behind_the_certificates_is_refused(tmp_path: Path) -> None:
    """Section 6: TLS needs every clock inside the certificates' validity window. The guide's own
    faketime recipe (section 6's operator block) with -1h instead of +2.5s, right after section 1
    made the certificates: one line saying "not valid yet", exit 3, before any network traffic."""
    if shutil.which("faketime") is None and shutil.which("apt-get"):
        subprocess.run(["apt-get", "install", "-y", "-q", "faketime"], capture_output=True, check=False)
    assert shutil.which("faketime"), "faketime is not installed (scripts/install-test-tools installs it)"
    blocks = guide_blocks()
    hosts = Hosts(_Loopback(), tmp_path)
    for b in blocks:
        if b.step == "certs":
            for cmd in b.commands:
                hosts.run("trusted", cmd)
    shutil.copytree(tmp_path / "trusted" / "home" / "teleop-certs", tmp_path / "operator" / "home" / "teleop-certs")
    for b in blocks:
        if b.step == "install" and b.host in ("all", "operator"):
            for cmd in b.commands:
                hosts.run("operator", cmd)
    (cmd,) = next(b.commands for b in blocks if b.step == "clockshift")
    assert "faketime -f +2.5s" in cmd
    behind = cmd.replace("faketime -f +2.5s", "faketime -f -1h")
    r = subprocess.run(hosts.argv("operator", behind), cwd=tmp_path / "operator" / "home", env=hosts.env("operator"),
                       capture_output=True, text=True, timeout=60, check=False)
    print(f"\nan operator host 1 h behind: exit {r.returncode}: {r.stderr.strip()}")
    assert r.returncode == 3, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "is not valid yet (notBefore" in r.stderr, r.stderr
