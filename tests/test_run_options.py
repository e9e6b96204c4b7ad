"""`teleop run` passes its real-time options to every child and records what each process got."""

from __future__ import annotations

import argparse
from pathlib import Path

from teleop.shared.commands import orchestrate


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    orchestrate.add_arguments(p)
    return p.parse_args(list(argv))


def test_realtime_reaches_every_child() -> None:
    """The control loops get --rt-priority itself, the channel (and the router) one below: they yield a
    core to a loop whose tick is due (orchestrate.rt_priority_of)."""
    a = _args("--realtime", "--rt-priority", "20", "--rt-threads", "caller")
    for role, prio in (("operator", "20"), ("channel", "19"), ("slave", "20")):
        cmd = orchestrate._child_cmd(role, a, "tcp/127.0.0.1:1", "n", Path("/tmp/p"), "rid", None)
        i = cmd.index("--realtime")
        assert cmd[i + 1:i + 5] == ["--rt-priority", prio, "--rt-threads", "caller"], cmd
    assert orchestrate.rt_priority_of("router", 20) == 19
    assert orchestrate.rt_priority_of("channel", 1) == 1  # never below SCHED_FIFO's lowest


def test_no_realtime_unless_asked() -> None:
    a = _args()
    assert not a.realtime
    for role in ("operator", "channel", "slave"):
        cmd = orchestrate._child_cmd(role, a, "tcp/127.0.0.1:1", "n", Path("/tmp/p"), "rid", None)
        assert "--realtime" not in cmd and "--rt-priority" not in cmd


def test_control_samples_travel_at_real_time_priority_and_block() -> None:
    import threading

    from teleop.shared.commands.orchestrate import free_port
    from teleop.shared.runtime.node import sample_publisher
    from teleop.shared.runtime.session import SessionOptions, open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    got: list = []
    ev = threading.Event()
    with open_session(SessionOptions(mode="router", listen=[ep]), "router") as router, \
            open_session(SessionOptions(mode="client", connect=[ep]), "slave") as client:
        sub = router.declare_subscriber("t/ms", lambda s: (got.append(s.priority), ev.set()))
        pub = sample_publisher(client, "t/ms")
        assert str(pub.priority) == "Priority.REAL_TIME" and str(pub.congestion_control) == "CongestionControl.BLOCK"
        for _ in range(50):  # until the subscription has reached the client
            pub.put(b"x")
            if ev.wait(0.1):
                break
        sub.undeclare()
    assert got and all(str(p) == "Priority.REAL_TIME" for p in got), got
