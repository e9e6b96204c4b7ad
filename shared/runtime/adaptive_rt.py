"""The adaptive playout delay of a distributed end (issue 22, docs/adaptive-h.md).

Each end runs the delay manager of the direction it receives (core/adaptive.Direction: the slave
m->s, the operator s->m) on the delays its mailbox reconstructs, and a shadow of the other end's
direction. A change it proposes goes to the other end as a sealed control message on the run's
control key ({"cmd": "h_change", "nonce": the run's, "change": HChange}), naming the switch tick
n_switch far enough ahead (the other direction's playout delay and a margin); the other end's shadow
agrees it on receipt. Both ends then step the same Retimer, so their d at every tick, and the slave's
re-designed DGPC, are those of `teleop sim` with the same channel. A message that arrives at or
after its n_switch is counted (`late_changes`) and is an event: the ends then disagree for a while.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from ..core.adaptive import DIRECTIONS, Direction, HChange, change_event
from .node import Node, PlayoutWorker, _ctl_bytes, ctl_key, take_due

OWN = {"slave": "ms", "operator": "sm"}  # the direction each end receives, measures and proposes


class AdaptiveEnd:
    """One end's adaptive playout: take(n, state) replaces take_due at every tick."""

    def __init__(self, node: Node, rx: PlayoutWorker, d_own: int, d_back: int):
        scen = node.scen
        self.node, self.rx, self.Ts = node, rx, scen.Ts
        name = OWN[node.role]
        other = next(d for d in DIRECTIONS if d != name)
        self.own = Direction(name, scen.playout, scen.Ts, d_own)
        self.back = Direction(other, scen.playout, scen.Ts, d_back)
        self._inbox: deque[HChange] = deque(maxlen=64)
        self._last: Any = None
        self.late_changes = 0
        self.events: list[dict] = []  # the own direction's completed changes (supervisor event form)
        node.on_h_change = self._on_message

    def _on_message(self, msg: dict) -> str | None:
        """Zenoh's thread: a sealed h_change of this run (Node._ctl checked seal and nonce)."""
        try:
            ch = HChange.from_dict(msg.get("change"))
        except ValueError:
            return "bad_h_change"
        if ch.direction != self.back.name:
            return None  # this end's own message, back from the router
        self._inbox.append(ch)
        return None

    def _publish(self, ch: HChange) -> None:
        node = self.node
        nonce = node._start.nonce if node._start is not None else b""
        msg = {"cmd": "h_change", "nonce": bytes(nonce), "change": ch.to_dict()}
        node.session.put(ctl_key(node.keys), _ctl_bytes(node.keys, msg, node.auth))

    def take(self, n: int, state: type) -> tuple[Any, float, int, bool]:
        """(sample or None, its delay, late arrivals, repeat) for tick n, as sim.Loop._adaptive_takes."""
        while self._inbox:
            ch = self._inbox.popleft()
            if n >= ch.n_switch:
                self.late_changes += 1
                self.node.event("h_change_late", f"{ch.direction} change for tick {ch.n_switch} received at tick {n}",
                                n=n)
            self.back.agree(ch)
        ch = self.own.observe(n, self.rx.drain_arrivals(), self.back.d)
        if ch is not None:
            self._publish(ch)
        k, repeat, d, done = self.own.take_index(n)
        self.back.take_index(n)
        if done is not None:
            self.events.append(change_event(done, n, self.Ts))
        if repeat:  # late arrivals are counted at the next take, as offline
            self.own.note_take(self._last is not None)
            return self._last, math.nan, 0, True
        vec, delay, late = take_due(self.rx, n, d, state, k=k, retake=self.own.retimer.retake)
        self._last = vec
        self.own.note_take(vec is not None)
        return vec, delay, late, False

    def summary(self) -> dict:
        return {"h_own_s": self.own.d * self.Ts, "h_back_s": self.back.d * self.Ts,
                "changes": [c.to_dict() for c in self.own.changes],
                "back_changes": [c.to_dict() for c in self.back.changes], "late_changes": self.late_changes}
