"""deploy/systemd: every unit passes `systemd-analyze verify`, and every unit's ExecStart, expanded with
its env files the way systemd expands it (specifiers %i/%p, then ${VAR} one argument, $VAR split on
whitespace), is a command line the real `teleop` argument parser accepts, for both transports."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from teleop.shared.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
SYSTEMD = REPO / "deploy" / "systemd"
ENV = SYSTEMD / "env"
ROLES = ("operator", "channel", "slave")
TRANSPORTS = ("mtls", "tcp")
# where deploy/README.md's install steps put the files the units name
INSTALLED = {"/etc/teleop/zenoh/tcp/": REPO / "deploy" / "zenoh", "/etc/teleop/zenoh/": REPO / "deploy" / "zenoh" / "mtls"}


def unit_files() -> list[Path]:
    return sorted(SYSTEMD.glob("*.service"))


def parse_unit(path: Path) -> dict[str, list[str]]:
    """Section.Key -> values in order (EnvironmentFile= may repeat); continuation lines joined."""
    out: dict[str, list[str]] = {}
    section = ""
    text = re.sub(r"\\\n", " ", path.read_text())
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


def specifiers(text: str, unit_name: str) -> str:
    """The specifiers the units use: %i (instance), %p (prefix), %n (full name), %%."""
    prefix, _, rest = unit_name.partition("@")
    instance = rest.rsplit(".", 1)[0] if rest else ""
    table = {"i": instance, "I": instance, "p": prefix, "n": unit_name, "%": "%"}

    def sub(m: re.Match) -> str:
        if m.group(1) not in table:
            raise AssertionError(f"{unit_name}: specifier %{m.group(1)} not handled by this test")
        return table[m.group(1)]
    return re.sub(r"%(.)", sub, text)


def read_env(path: Path) -> dict[str, str]:
    """systemd's EnvironmentFile=: KEY=VALUE lines, # and ; comments, surrounding quotes removed."""
    env = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: not KEY=VALUE: {line!r}"
        value = value.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "\"'":
            value = value[1:-1]
        env[key.strip()] = value
    return env


def expand_exec(cmdline: str, env: dict[str, str], unit: str) -> list[str]:
    """systemd.service(5) "Command lines": a word that is exactly $VAR becomes the value split on
    whitespace (zero or more words); ${VAR} anywhere in a word is replaced by the value, one word."""
    argv: list[str] = []
    for word in shlex.split(cmdline):
        m = re.fullmatch(r"\$(\w+)", word)
        if m:
            assert m.group(1) in env, f"{unit}: ${m.group(1)} is set by no env file"
            argv += env[m.group(1)].split()
            continue

        def sub(m: re.Match) -> str:
            assert m.group(1) in env, f"{unit}: ${{{m.group(1)}}} is set by no env file"
            return env[m.group(1)]
        word = re.sub(r"\$\{(\w+)\}", sub, word)
        assert "$" not in word, f"{unit}: {word!r}: $VAR inside a word is not expanded by systemd; use ${{VAR}}"
        argv.append(word)
    return argv


def instances(unit: Path) -> list[str]:
    return [unit.name.replace("@.", f"@{t}.") for t in TRANSPORTS] if "@." in unit.name else [unit.name]


def expanded(unit: Path, name: str) -> tuple[list[str], dict[str, list[str]]]:
    u = parse_unit(unit)
    env: dict[str, str] = {}
    for value in u.get("Service.EnvironmentFile", []):
        f = specifiers(value, name).lstrip("-")
        assert f.startswith("/etc/teleop/"), f
        local = ENV / f.removeprefix("/etc/teleop/")
        assert local.is_file(), f"{name}: EnvironmentFile {f}: no template {local.relative_to(REPO)}"
        env.update(read_env(local))  # a later file overrides an earlier one, as in systemd
    (cmd,) = u["Service.ExecStart"]
    return expand_exec(specifiers(cmd, name), env, name), u


def installed_path(p: str) -> Path | None:
    for prefix, local in INSTALLED.items():
        if p.startswith(prefix):
            return local / p.removeprefix(prefix)
    return None


def test_the_expected_units_are_there() -> None:
    names = {u.name for u in unit_files()}
    assert names == {"teleop-router@.service", "teleop-zenohd.service", "teleop-operator@.service",
                     "teleop-channel@.service", "teleop-slave@.service"}


@pytest.mark.parametrize("unit", unit_files(), ids=lambda p: p.name)
def test_systemd_analyze_verify(unit: Path, tmp_path: Path) -> None:
    """The unit as installed (each template as its two instances), with the program paths pointed at
    binaries that exist here (verify checks that ExecStart's program is executable)."""
    sa = shutil.which("systemd-analyze")
    if sa is None and os.geteuid() == 0 and shutil.which("apt-get"):  # CI runs as root
        subprocess.run(["apt-get", "install", "-y", "-q", "systemd"], capture_output=True, check=False)
        sa = shutil.which("systemd-analyze")
    if sa is None:
        pytest.fail("systemd-analyze not found: scripts/install-test-tools installs systemd")
    teleop = Path(sys.executable).with_name("teleop")
    assert teleop.exists(), teleop
    for name in instances(unit):
        text = unit.read_text().replace("/opt/teleop-dgpc/.venv/bin/teleop", str(teleop))
        text = text.replace("/usr/local/bin/zenohd", shutil.which("true") or "/bin/true")
        (tmp_path / name).write_text(text)
        r = subprocess.run([sa, "verify", str(tmp_path / name)], capture_output=True, text=True, timeout=60,
                           check=False)
        print(f"\n{name}: systemd-analyze verify rc {r.returncode} {r.stderr.strip() or '(no warnings)'}")
        assert r.returncode == 0 and not r.stderr.strip() and not r.stdout.strip(), r.stderr + r.stdout


@pytest.mark.parametrize("unit", unit_files(), ids=lambda p: p.name)
def test_exec_start_expands_to_a_valid_command_line(unit: Path) -> None:
    for name in instances(unit):
        argv, u = expanded(unit, name)
        print(f"\n{name}: {shlex.join(argv)}")
        transport = "tcp" if "@tcp." in name else "mtls"
        for flag in ("--zenoh-config", "-c"):
            if flag in argv:
                cfg = installed_path(argv[argv.index(flag) + 1])
                assert cfg is not None and cfg.is_file(), (name, cfg)
                if "zenohd" not in name:  # zenohd.env names one config; it chooses the transport itself
                    assert ('protocols: ["tls"]' in cfg.read_text()) == (transport == "mtls"), (name, cfg)
        if argv[0] == "/usr/local/bin/zenohd":
            assert argv[1] == "-c" and len(argv) == 3, argv
            continue
        assert argv[0] == "/opt/teleop-dgpc/.venv/bin/teleop", argv
        role = argv[1]
        args = build_parser().parse_args(argv[1:])  # SystemExit(2) on any flag the parser does not know
        assert args.cmd == role
        tls = [a for a in argv if a.startswith("--tls-")]
        if transport == "mtls":
            assert tls == ["--tls-ca", "--tls-cert", "--tls-key"], argv
            if role != "router":
                assert str(args.tls_cert) == f"/etc/teleop/certs/{role}.pem"
                assert args.connect and args.connect[0].startswith("tls/"), args.connect
            else:
                assert str(args.tls_cert) == "/etc/teleop/certs/router.pem"
        else:
            assert tls == [], argv
            if role != "router":
                assert args.connect and args.connect[0].startswith("tcp/"), args.connect
        if role == "router":
            continue
        assert str(args.runs_dir) == "/var/lib/teleop/runs"
        assert args.name == "lab1" and args.scenario == "paper-1"
        if role in ("operator", "slave"):
            assert str(args.sample_key) == "/etc/teleop/certs/sample.key" and not args.insecure
        restart = u["Service.Restart"][0]
        if role == "operator":
            assert args.lead and not getattr(args, "repeat", False) and restart == "no"
        elif role == "channel":
            assert args.repeat and restart == "always"
        else:
            assert args.repeat and restart == "on-failure" and u["Service.RestartPreventExitStatus"] == ["2"]
            assert "Unit.StartLimitBurst" in u and "Unit.StartLimitIntervalSec" in u


def test_no_unit_orders_itself_after_a_router_on_another_host() -> None:
    for unit in unit_files():
        after = " ".join(parse_unit(unit).get("Unit.After", []))
        assert "teleop-router" not in after and "zenohd" not in after, unit.name


def test_every_unit_says_why_it_restarts_as_it_does() -> None:
    for unit in unit_files():
        lines = unit.read_text().splitlines()
        i = next(n for n, line in enumerate(lines) if line.startswith("Restart="))
        assert lines[i - 1].startswith("#"), f"{unit.name}: no comment above {lines[i]}"
