"""Peer liveness over Zenoh liveliness tokens (docs/liveness-and-clocks.md).

Every role holds the token `teleop/<name>/alive/<role>` for its session's lifetime. Zenoh deletes it
for the others when the holder undeclares it, when its session closes or its process dies (the router
sees the TCP connection go: a few ms), or when its link lease expires (a hung or SIGSTOP'd process, a
cable pulled: about the lease, 1 s with the project's configs). Tokens of one key are aggregated by
Zenoh: a restarted process whose new token appears before the old one expired is seen as still alive.

`PeerStates` is the pure part (time, role, put/delete in; state and events out), `PeerWatch` the thin
Zenoh wiring (a liveliness subscriber with history, so a peer already up is seen), `Liveness` the
token plus the watch of the other roles, as `Node` holds it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from ..core.protocol import Keys

PEER_SEEN = "peer_seen"  # first sighting (also the ones already up when the watch starts)
PEER_LOST = "peer_lost"
PEER_BACK = "peer_back"
ALIVE = "alive"


def alive_key(name: str, role: str) -> str:
    return f"{Keys.ROOT}/{name}/{ALIVE}/{role}"


def role_of(key: str) -> str:
    """The role of a `teleop/<name>/alive/<role>` key."""
    return key.rsplit("/", 1)[-1]


class PeerStates:
    """State of each watched peer: None (never seen), True (alive), False (lost); events on changes.

    observe(t_wall, role, alive) applies one liveliness sample; a repeated put or delete changes
    nothing. Events: {"t_wall", "role", "kind": "peer_seen" | "peer_lost" | "peer_back"}; a lost
    peer's event also has `down_s` when it comes back."""

    def __init__(self, peers: Iterable[str]):
        self.peers = tuple(peers)
        self._alive: dict[str, bool | None] = {p: None for p in self.peers}
        self._since: dict[str, float] = {}  # t_wall of the last change
        self.lost = {p: 0 for p in self.peers}
        self.down_s = {p: 0.0 for p in self.peers}  # total time lost (closed intervals only)
        self._events: list[dict] = []

    def observe(self, t_wall: float, role: str, alive: bool) -> dict | None:
        if role not in self._alive:
            return None
        prev = self._alive[role]
        if prev == alive or (prev is None and not alive):
            if prev is None:  # a delete before any put: known to be absent
                self._alive[role] = False
                self._since[role] = t_wall
            return None
        ev: dict[str, Any] = {"t_wall": t_wall, "role": role}
        if alive:
            if prev is None:
                ev["kind"] = PEER_SEEN
            else:
                ev["kind"] = PEER_BACK
                down = t_wall - self._since.get(role, t_wall)
                ev["down_s"] = down
                self.down_s[role] += down
        else:
            ev["kind"] = PEER_LOST
            self.lost[role] += 1
        self._alive[role] = alive
        self._since[role] = t_wall
        self._events.append(ev)
        return ev

    def alive(self, role: str) -> bool | None:
        return self._alive.get(role)

    def drain(self) -> list[dict]:
        ev, self._events = self._events, []
        return ev

    def snapshot(self, t_wall: float | None = None) -> dict[str, dict]:
        """Per peer: alive, times lost, total time down (including an ongoing outage at t_wall)."""
        out = {}
        for p in self.peers:
            down = self.down_s[p]
            if self._alive[p] is False and t_wall is not None and self.lost[p]:
                down += max(t_wall - self._since.get(p, t_wall), 0.0)
            out[p] = {"alive": self._alive[p], "lost": self.lost[p], "down_s": down}
        return out


class PeerWatch:
    """Liveliness subscriber on `teleop/<name>/alive/*` with history. Thread-safe.

    Events are stamped with `clock` (the wall clock) in Zenoh's callback, as the sample arrives."""

    def __init__(self, session: zenoh.Session, name: str, peers: Iterable[str],
                 clock: Callable[[], float] = time.time):
        self.clock = clock
        self.states = PeerStates(peers)
        self._lock = threading.Lock()
        self._sub = session.liveliness().declare_subscriber(alive_key(name, "*"), self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        t = self.clock()
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self.states.observe(t, role_of(str(sample.key_expr)), alive)

    def alive(self, role: str) -> bool | None:
        """True: its token is there; False: it went away; None: never seen."""
        with self._lock:
            return self.states.alive(role)

    def drain_events(self) -> list[dict]:
        with self._lock:
            return self.states.drain()

    def snapshot(self) -> dict[str, dict]:
        with self._lock:
            return self.states.snapshot(self.clock())

    def close(self) -> None:
        self._sub.undeclare()


def declare_alive(session: zenoh.Session, name: str, role: str) -> zenoh.LivelinessToken:
    return session.liveliness().declare_token(alive_key(name, role))


class Liveness:
    """This role's token plus a watch of the other roles (`Node.liveness`)."""

    def __init__(self, session: zenoh.Session, name: str, role: str, peers: Iterable[str],
                 clock: Callable[[], float] = time.time):
        self.role = role
        self.token = declare_alive(session, name, role)
        self.watch = PeerWatch(session, name, [p for p in peers if p != role], clock)

    def alive(self, role: str) -> bool | None:
        return self.watch.alive(role)

    def drain_events(self) -> list[dict]:
        return self.watch.drain_events()

    def snapshot(self) -> dict[str, dict]:
        return self.watch.snapshot()

    def close(self) -> None:
        self.watch.close()
        self.token.undeclare()
