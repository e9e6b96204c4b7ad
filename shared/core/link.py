"""Offline links: what the network and the playout do to one direction's samples (pure).

The distributed run is step-indexed (docs/timing.md): the sample of state k is created during tick
k - 1, at epoch + (k - 1) Ts, and the receiver takes it at tick k + d, at epoch + (k + d) Ts. It is
used if it arrived by then, otherwise it is missing at that tick ("late" if it arrives later).
`ImpairedLink` applies the channel process's own impairment model (impairments.Impairment: same
config, same seed, same draws in the same order) to that timeline, so `teleop sim --channel-config`
sees exactly the losses, bursts and outages that `teleop run --channel-config` sees. The one
difference is transport and scheduling time (well under a millisecond on loopback), which matters
only for a sample whose emulated delay puts it within that margin of its tick.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence

import numpy as np

from .impairments import Impairment, ImpairmentConfig


class ImpairedLink:
    """One direction: put(k, vec) at the sender's tick k-1, get(k) at the receiver's tick k+d."""

    def __init__(self, cfg: ImpairmentConfig, seed: int, d: int, Ts: float,
                 changes: Sequence[tuple[int, ImpairmentConfig]] = ()):
        self.imp = Impairment(cfg, seed)  # t0 = 0: outage windows are relative to the epoch
        for k, c in changes:  # the live network changes the channel applied, from step k on
            self.imp.schedule(k, c)
        self.d, self.Ts = d, Ts
        self._by_k: dict[int, tuple[float, np.ndarray]] = {}  # earliest arrival of each k
        self._late: list[tuple[float, int]] = []  # (arrival, k) of samples whose tick has passed
        self._arrivals: list[tuple[float, int, float]] = []  # (arrival, k, delay) not yet drained
        self._late_vec: dict[int, tuple[float, np.ndarray]] = {}  # missed at their tick: for retake()
        self.retaken = 0
        self.last_taken = 0
        self.sent = self.taken = self.missing = self.late = self.skipped = 0

    def put(self, k: int, vec: np.ndarray) -> None:
        t_send = (k - 1) * self.Ts
        self.sent += 1
        times = self.imp.process(k, t_send, t_send)
        if times:
            self._by_k[k] = (min(times), np.asarray(vec, float).copy())
            heapq.heappush(self._arrivals, (min(times), k, min(times) - t_send))

    def drain_delays(self, t: float) -> list[float]:
        """The one-way delays of the samples (first copies) that arrived by receiver time t and were
        not drained before, in arrival order: what the receiver's playout measures (the delay manager's input)."""
        out = []
        while self._arrivals and self._arrivals[0][0] <= t + 1e-12:
            out.append(heapq.heappop(self._arrivals)[2])
        return out

    def get(self, k: int, t_tick: float | None = None) -> tuple[np.ndarray | None, int]:
        """(the sample of state k if it is there at its tick, else None; late arrivals since the
        last call: samples that arrived after their own tick, by now). t_tick: the receiver's tick
        (default: tick k + d, the constant playout)."""
        if t_tick is None:
            t_tick = (k + self.d) * self.Ts
        for kk in range(self.last_taken + 1, k):  # skipped ticks: gone
            self._expire(kk)
        self.last_taken = max(self.last_taken, k)
        got = self._by_k.pop(k, None)
        out = None
        if got is not None and got[0] <= t_tick + 1e-12:
            out = got[1]
            self.taken += 1
        else:
            self.missing += 1
            if got is not None:
                heapq.heappush(self._late, (got[0], k))
                self._late_vec[k] = got
                while len(self._late_vec) > 4096:  # bounded: the oldest go (a dict keeps insertion order)
                    del self._late_vec[next(iter(self._late_vec))]
        n_late = 0
        while self._late and self._late[0][0] <= t_tick:
            heapq.heappop(self._late)
            n_late += 1
        self.late += n_late
        return out, n_late

    def retake(self, k: int, t_tick: float) -> np.ndarray | None:
        """A k missed at its own tick, taken again (a rewinding raise of the playout delay): its copy if
        it has arrived by t_tick (playout.Mailbox.retake)."""
        got = self._late_vec.pop(k, None)
        if got is None or got[0] > t_tick + 1e-12:
            return None
        self.retaken += 1
        return got[1]

    def _expire(self, k: int) -> None:
        """A k the consumer skipped (a lower playout delay, playout.Retimer): not a take, so its sample,
        arrived or not, is discarded and never late (playout.Mailbox's `skipped`)."""
        self._by_k.pop(k, None)
        self.skipped += 1

    def stats(self) -> dict:
        return {"sent": self.sent, "taken": self.taken, "missing": self.missing, "late_arrivals": self.late, "skipped": self.skipped, "retaken": self.retaken,
                "impairment": self.imp.stats()}


__all__ = ["ImpairedLink"]
