"""Test harness around deploy/netns/netns.sh: create/remove the op/chan/slave/mon/router namespaces and run
processes inside them. Import it by path (deploy/ is not a package):

    spec = importlib.util.spec_from_file_location("netns_harness", "deploy/netns/harness.py")

Tests call `unavailable_reason()` first and skip with that reason when namespaces cannot be made here
(not root, no iproute2, `ip netns add` not permitted in a container...).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

SCRIPT = Path(__file__).with_name("netns.sh")
SUBNET = "10.213.0"
HOST_NUMBER = {"router": 1, "op": 2, "chan": 3, "slave": 4, "mon": 5}  # mon: a monitoring host
ROUTER_IP = f"{SUBNET}.{HOST_NUMBER['router']}"


def unavailable_reason() -> str | None:
    """None if network namespaces can be created here, else a one-line reason to skip."""
    if shutil.which("ip") is None:
        return "iproute2 `ip` not found (apt-get install iproute2)"
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    probe = f"tprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, check=False)
    if r.returncode != 0:
        return f"`ip netns add` not permitted here: {r.stderr.strip() or r.returncode}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, check=False)
    return None


@dataclass
class Topology:
    """The five namespaces; a context manager that always removes them."""

    prefix: str = "tp"
    subnet: str = SUBNET
    netem: str | None = None
    procs: list[subprocess.Popen] = field(default_factory=list)

    def _env(self) -> dict[str, str]:
        env = dict(os.environ, NETNS_PREFIX=self.prefix, NETNS_SUBNET=self.subnet)
        if self.netem:
            env["NETEM"] = self.netem
        return env

    def up(self) -> None:
        subprocess.run(["bash", str(SCRIPT), "up"], check=True, capture_output=True, text=True, env=self._env())

    def down(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)
        self.procs.clear()
        subprocess.run(["bash", str(SCRIPT), "down"], check=False, capture_output=True, env=self._env())

    def __enter__(self) -> Self:
        self.up()
        return self

    def __exit__(self, *exc: object) -> None:
        self.down()

    def ns(self, host: str) -> str:
        return f"{self.prefix}-{host}"

    def ip(self, host: str) -> str:
        return f"{self.subnet}.{HOST_NUMBER[host]}"

    def argv(self, host: str, cmd: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(host), *cmd]

    def run(self, host: str, cmd: Sequence[str], **kw) -> subprocess.CompletedProcess:
        kw.setdefault("capture_output", True)
        kw.setdefault("text", True)
        return subprocess.run(self.argv(host, cmd), check=kw.pop("check", False), **kw)

    def popen(self, host: str, cmd: Sequence[str], **kw) -> subprocess.Popen:
        """Started inside `host`; killed by down() if still running."""
        p = subprocess.Popen(self.argv(host, cmd), **kw)
        self.procs.append(p)
        return p
