"""The distributed end of the adaptive playout (shared/runtime/adaptive_rt.py) with a stub node and a
real Mailbox: the h_change message it sends for a step up, what it refuses, and a late agreement."""

from __future__ import annotations

from dataclasses import replace

import msgpack
from teleop.shared.core import scenario
from teleop.shared.core.adaptive import HChange, PlayoutConfig
from teleop.shared.core.playout import Mailbox
from teleop.shared.core.protocol import Keys, MasterSample
from teleop.shared.core.samples import MasterState
from teleop.shared.runtime.adaptive_rt import AdaptiveEnd
from teleop.shared.runtime.node import Start

TS = 0.05


class _Node:
    """What AdaptiveEnd uses of node.Node: scen, role, on_h_change, _start, keys, auth, session.put, event."""

    def __init__(self, role: str):
        s = scenario.load("paper-1")
        self.scen = replace(s, delay_ms=0.05, delay_sm=0.05, dgpc=replace(s.dgpc, h=0.05),
                            playout=PlayoutConfig(h="auto", h_max=2.0))
        self.role, self.on_h_change, self.auth = role, None, None
        self._start = Start(0.0, 400, "orchestrator", b"\x01" * 16)
        self.keys = Keys("t")
        self.session = self
        self.sent: list[dict] = []
        self.events: list[tuple[str, int | None]] = []

    def put(self, key: str, data: bytes) -> None:
        assert key == "teleop/t/ctl"
        self.sent.append(msgpack.unpackb(data, raw=False))

    def event(self, kind: str, detail: str = "", n: int | None = None) -> None:
        self.events.append((kind, n))


class _Rx:
    """PlayoutWorker's take side over a Mailbox whose clock is the test's."""

    ext_len = 0

    def __init__(self):
        self.buf = Mailbox(4096, start=1, ahead=200)
        self.buf.track_arrivals()
        self.t = 0.0

    def take(self, k):
        return self.buf.take(k, self.t)

    def retake(self, k):
        return self.buf.retake(k, self.t)

    def drain_late(self):
        return self.buf.drain_late()

    def drain_arrivals(self):
        return self.buf.drain_arrivals()


def _run(end: AdaptiveEnd, rx: _Rx, delay_of, n_ticks: int) -> list:
    """Samples of state k sent at (k - 1) Ts with delay_of(k), pushed as they arrive; one take per tick."""
    pending = sorted(((k - 1) * TS + delay_of(k), k) for k in range(1, n_ticks + 1))
    got = []
    for n in range(n_ticks):
        rx.t = n * TS
        while pending and pending[0][0] <= rx.t + 1e-12:
            t_arr, k = pending.pop(0)
            rx.buf.push(MasterSample(seq=k, k=k, t_send=(k - 1) * TS, x_m=float(k), v_m=0.0, F_h=0.0, F_e_felt=0.0),
                        t_arr)
        got.append(end.take(n, MasterState))
    return got


def test_a_step_up_is_proposed_sealed_with_the_run_and_switched_at_its_tick():
    node, rx = _Node("slave"), _Rx()
    end = AdaptiveEnd(node, rx, 1, 1)
    assert node.on_h_change is not None
    got = _run(end, rx, lambda k: 0.065 if k <= 100 else 0.765, 200)
    assert len(node.sent) == 1
    msg = node.sent[0]
    assert msg["cmd"] == "h_change" and msg["nonce"] == b"\x01" * 16
    ch = HChange.from_dict(msg["change"])
    assert (ch.direction, ch.d_old, ch.d_new, ch.kind) == ("ms", 1, 16, "raise")
    assert ch.n_switch == ch.n + 1 + 1 + 1  # d_back = 1, one period of slack, ceil(margin / Ts) = 1
    assert end.own.d == 16 and [e["kind"] for e in end.events] == ["h_changed"]
    # proposed in the gap (the last take missing): a rewind, at once onto the late copies, not repeats
    assert ch.rewind and not any(g[3] for g in got)
    assert got[ch.n_switch][0] is not None and got[ch.n_switch][0].x_m == ch.n_switch - 16
    assert rx.buf.retaken == 15  # k = n_switch - 16 .. n_switch - 2, the last one taken (missing) at d = 1
    assert got[-1][0] is not None and got[-1][0].x_m == 199 - 16  # tracking at the new d


def test_refusals_echo_and_a_late_agreement():
    node, rx = _Node("operator"), _Rx()
    end = AdaptiveEnd(node, rx, 1, 1)
    good = HChange("ms", 1, 4, 10, 14, "raise", "r").to_dict()
    assert node.on_h_change({"change": {**good, "n_switch": 5}}) == "bad_h_change"
    assert node.on_h_change({"change": "junk"}) == "bad_h_change"
    assert node.on_h_change({"change": HChange("sm", 1, 4, 10, 14, "raise", "r").to_dict()}) is None  # own echo
    assert node.on_h_change({"change": good}) is None
    _run(end, rx, lambda k: 0.065, 20)
    assert end.back.d == 4 and end.late_changes == 0  # the slave's m->s change, agreed before its tick 14
    assert node.on_h_change({"change": HChange("ms", 4, 6, 15, 18, "raise", "r").to_dict()}) is None
    rx2 = _Rx()
    end2 = AdaptiveEnd(node, rx2, 1, 4)
    assert node.on_h_change({"change": HChange("ms", 4, 6, 15, 18, "raise", "r").to_dict()}) is None
    _run(end2, rx2, lambda k: 0.065, 25)  # first received at tick 0 < 18: in time
    assert end2.late_changes == 0
    end2._inbox.append(HChange("ms", 6, 8, 20, 22, "raise", "r"))
    end2.take(30, MasterState)  # processed at tick 30 >= 22: late, counted and an event
    assert end2.late_changes == 1 and node.events[-1] == ("h_change_late", 30)
