"""A client started before its router waits for it (backing off, saying what it waits for) instead of
exiting: the start order of a deployment is free, the router included."""

from __future__ import annotations

import argparse
import threading
import time

import pytest
from teleop.shared.commands.orchestrate import free_port
from teleop.shared.runtime.session import SessionError, SessionOptions, open_session


def test_client_waits_for_a_router_that_starts_later() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    lines: list[tuple[float, str]] = []
    t0 = time.monotonic()
    got: dict = {}

    def client() -> None:
        try:
            opts = SessionOptions(mode="client", connect=[ep], wait_router_s=30.0)
            with open_session(opts, "slave", on_wait=lambda m: lines.append((time.monotonic() - t0, m))) as s:
                got["routers"] = len(list(s.info.routers_zid()))
        except Exception as e:  # noqa: BLE001 - reported by the assertion below
            got["error"] = e

    th = threading.Thread(target=client)
    th.start()
    time.sleep(2.5)  # the client is waiting by now
    with open_session(SessionOptions(mode="router", listen=[ep]), "router"):
        th.join(20)
    assert not th.is_alive() and "error" not in got, got
    assert got["routers"] == 1
    assert lines[0][1].startswith(f"waiting for router {ep} (TCP connect refused)") and lines[0][0] < 1.0, lines
    assert lines[-1][1].startswith(f"router {ep} is up after"), lines
    up = float(lines[-1][1].split("after ")[1].split(" s")[0])
    assert 2.0 <= up < 6.0, lines  # backoff capped at 2 s: found within ~2 s of the router's start


def test_the_wait_is_bounded_and_says_how_to_wait_longer() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    t = time.monotonic()
    with pytest.raises(SessionError) as e:
        open_session(SessionOptions(mode="client", connect=[ep], wait_router_s=1.5), "operator")
    assert 1.4 < time.monotonic() - t < 5.0
    assert str(e.value) == (f"operator: cannot reach router {ep}: TCP connect refused — is the router running? "
                            "(waited 1.5 s; --wait-router S waits longer)")


def test_role_commands_wait_60_s_by_default() -> None:
    p = argparse.ArgumentParser()
    SessionOptions.add_arguments(p)
    assert SessionOptions.from_args(p.parse_args([])).wait_router_s == 60.0
    assert SessionOptions.from_args(p.parse_args(["--wait-router", "0"])).wait_router_s == 0.0
