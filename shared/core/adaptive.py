"""Adaptive playout delay at both ends (issue 22, docs/adaptive-h.md): the [playout] table, the
switch message and the per-direction bookkeeping both ends and the offline loop share (pure).

Each end runs a delay manager (delay_manager.py) on its incoming direction: the slave on m->s (it
proposes h_ms), the operator on s->m (h_sm). A proposal made at tick n names the tick of the switch,
n_switch = n + switch_lead(d of the other direction, margin): far enough ahead for the message, which
travels the other direction, to reach the other end before it. Both ends (and `teleop sim`) then
re-time their playout (playout.Retimer) and the slave re-designs its DGPC at the same tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from .delay_manager import DelayManager, DelayManagerConfig, Proposal, switch_lead
from .playout import RETIME_MODES, Retimer

DIRECTIONS = ("ms", "sm")
PROPOSER = {"ms": "slave", "sm": "operator"}  # the end that measures (receives) each direction


@dataclass(frozen=True)
class PlayoutConfig:
    """[playout]: h = a number (s, both directions, constant), "auto", or absent (the scenario's
    delay_ms / delay_sm, constant). With "auto" each direction starts at its scenario delay (clamped to
    [h_min, h_max]) and the delay manager's parameters apply."""

    h: float | str | None = None
    h_min: float = 0.05
    h_max: float = 2.0
    quantile: float = 0.97
    margin: float = 0.01          # s: transport and clock bound
    forget: float = 0.7
    interval_s: float = 0.5
    confirm: int = 3
    up_headroom: int = 1
    guard_s: float = 0.01
    down_hysteresis: int = 2
    down_hold_s: float = 1.0
    retime: str = "stepwise"      # "stepwise" (one period per tick) or "at-once"
    lower_every: int = 4          # stepwise: a lower h moves one period every this many ticks
    raise_every: int = 2          # stepwise: a higher h moves one period every this many ticks

    @property
    def auto(self) -> bool:
        return self.h == "auto"

    def dm_config(self) -> DelayManagerConfig:
        return DelayManagerConfig(h_min=self.h_min, h_max=self.h_max, quantile=self.quantile, forget=self.forget,
                                  interval_s=self.interval_s, margin_s=self.margin, confirm=self.confirm,
                                  up_headroom=self.up_headroom, guard_s=self.guard_s, down_hysteresis=self.down_hysteresis,
                                  down_hold_s=self.down_hold_s)

    def validate(self, Ts: float) -> None:
        h = self.h
        if isinstance(h, str) and h != "auto":
            raise ValueError(f'invalid [playout]: h = {h!r}: give a number of seconds or "auto"')
        bad = isinstance(h, bool) or not isinstance(h, int | float) or not math.isfinite(h) or h < 0 \
            or abs(round(h / Ts) * Ts - h) > 1e-9
        if h is not None and not isinstance(h, str) and bad:
            raise ValueError(f"invalid [playout]: h = {h!r} must be a non-negative multiple of Ts = {Ts} s")
        for name in ("lower_every", "raise_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"invalid [playout]: {name} = {v!r} must be an integer >= 1")
        if self.retime not in RETIME_MODES:
            raise ValueError(f"invalid [playout]: retime = {self.retime!r}: use one of {', '.join(RETIME_MODES)}")
        self.dm_config().validate(Ts)

    @classmethod
    def from_table(cls, table: Any, where: str = "[playout]") -> PlayoutConfig:
        if not isinstance(table, dict):
            raise ValueError(f"{where} must be a table")  # noqa: TRY004 (a config error is a ValueError)
        allowed = {f.name for f in fields(cls)}
        unknown = set(table) - allowed
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
        for key in ("confirm", "up_headroom", "down_hysteresis", "lower_every", "raise_every"):
            if key in table and (isinstance(table[key], bool) or not isinstance(table[key], int)):
                raise ValueError(f"{where}: {key} = {table[key]!r} must be an integer")
        for key in ("h_min", "h_max", "quantile", "margin", "forget", "interval_s", "down_hold_s", "guard_s"):
            if key in table and (isinstance(table[key], bool) or not isinstance(table[key], int | float)):
                raise ValueError(f"{where}: {key} = {table[key]!r} must be a number")
        return cls(**{k: (float(v) if isinstance(v, int) and k not in ("confirm", "up_headroom", "down_hysteresis", "lower_every", "raise_every")
                          else v) for k, v in table.items()})


@dataclass(frozen=True)
class HChange:
    """The switch message: direction's playout delay goes from d_old to d_new from tick n_switch on.
    Proposed at tick n by the end that receives that direction; carried sealed on the control path
    in a distributed run (to_dict / from_dict), the same object offline."""

    direction: str
    d_old: int
    d_new: int
    n: int
    n_switch: int
    kind: str
    reason: str
    rewind: bool = False  # proposed in a gap: at once, onto the late copies (playout.Retimer.schedule)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: Any) -> HChange:
        """Refuses (ValueError) anything but a well-formed change: the receiver counts and drops it."""
        if not isinstance(d, dict) or set(d) != {f.name for f in fields(cls)}:
            raise ValueError("h change: not a table with exactly the fields of HChange")
        ints = ("d_old", "d_new", "n", "n_switch")
        if any(isinstance(d[k], bool) or not isinstance(d[k], int) or d[k] < 0 for k in ints) \
                or d["direction"] not in DIRECTIONS or not all(isinstance(d[k], str) for k in ("kind", "reason")) \
                or not isinstance(d["rewind"], bool):
            raise ValueError("h change: bad field types")
        if d["n_switch"] <= d["n"]:
            raise ValueError("h change: n_switch must follow n")
        return cls(**d)


class Direction:
    """One direction's delay manager, re-timer and pending change."""

    def __init__(self, name: str, cfg: PlayoutConfig, Ts: float, d0: int):
        self.name, self.Ts = name, Ts
        self.dm = DelayManager(cfg.dm_config(), Ts, d0)
        self.retimer = Retimer(self.dm.d, cfg.retime, cfg.lower_every, cfg.raise_every)
        self.margin = cfg.margin
        self.pending: HChange | None = None
        self.changes: list[HChange] = []
        self.missing = False  # the last take found nothing (note_take): a raise now rewinds

    @property
    def d(self) -> int:
        return self.retimer.d

    def observe(self, n: int, delays: list[float], d_back: int) -> HChange | None:
        """At the receiving end's tick n: the delays that arrived by then; a change to send, or None."""
        lead = switch_lead(d_back, self.margin, self.Ts)
        self.dm.feed(n, delays, lead)
        if self.pending is not None or self.retimer.pending:
            return None
        p: Proposal | None = self.dm.propose(n)
        if p is None:
            return None
        ch = HChange(self.name, p.d_old, p.d_new, n, n + lead, p.kind, p.reason,
                     rewind=self.missing and p.d_new > p.d_old)
        self.agree(ch)
        return ch

    def agree(self, ch: HChange) -> None:
        """A change this end proposed, or received from the other end: scheduled for its n_switch."""
        self.pending = ch
        self.retimer.schedule(ch.n_switch, ch.d_new, ch.rewind)

    def note_take(self, present: bool) -> None:
        """What this tick's take (or repeat) handed over: a sample, or nothing."""
        self.missing = not present

    def take_index(self, n: int) -> tuple[int, bool, int, HChange | None]:
        """(k, repeat, d, the change that took effect at this tick or None); retimer.retake says the k is
        one consumed before (take its late copy)."""
        k, repeat, d = self.retimer.at(n)
        done = None
        if self.pending is not None and n >= self.pending.n_switch and not self.retimer.pending:
            done, self.pending = self.pending, None
            self.dm.accept(done.d_new)
            self.changes.append(done)
        return k, repeat, d, done


def change_event(ch: HChange, n: int, Ts: float) -> dict[str, Any]:
    """The supervisor event of a completed change (supervisor.event's fields)."""
    return {"t_s": round(n * Ts, 9), "n": n, "role": PROPOSER[ch.direction], "kind": "h_changed",
            "detail": f"h_{ch.direction} {ch.d_old * Ts:.3g} s -> {ch.d_new * Ts:.3g} s (d {ch.d_old} -> {ch.d_new}), "
                      f"proposed at tick {ch.n}, switched over ticks {ch.n_switch}-{n}: {ch.kind}: {ch.reason}"}


__all__ = ["DIRECTIONS", "PROPOSER", "Direction", "HChange", "PlayoutConfig", "change_event"]
