"""`teleop bench --hostile`: what one refused sample costs the receiver (microseconds, by the path it
takes), and the channel's pending heap under a flood (issue 8).

Every path is the processes' own code: `PlayoutWorker._on_sample` (the Zenoh callback of the
operator and the slave: payload copy, lock, tag, decode, mailbox) and the channel's
`Direction._on_sample` (decode, O(1) refusals, impairment, heap), fed with stand-ins for the Zenoh
sample and session. A genuine accepted sample is measured beside the refusals for scale. The cost
bounds the hostile rate a receiver can absorb: at c us per refusal, r refusals per second take
r * c * 1e-6 of a core (plus Zenoh's own delivery, which `teleop run` under attack measures)."""

from __future__ import annotations

import statistics
import time
import types
from typing import Any

from ..core.auth import SampleAuth
from ..core.protocol import MasterSample, SlaveSample, encode

NONCE = bytes(range(16))


class _Session:
    def declare_subscriber(self, key: str, cb: Any) -> Any:
        self.cb = cb
        return types.SimpleNamespace(undeclare=lambda: None)

    def declare_publisher(self, key: str, **kw: Any) -> Any:
        return types.SimpleNamespace(put=lambda payload: None)


def _zs(payload: bytes) -> Any:
    return types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda: payload))


def _per_call_us(fn: Any, items: list, batches: int = 7) -> dict:
    """Median and best over batches of the per-item time of fn(item) over all items."""
    per = []
    for _ in range(batches):
        t0 = time.perf_counter()
        for it in items:
            fn(it)
        per.append((time.perf_counter() - t0) / len(items) * 1e6)
    return {"median_us": statistics.median(per), "best_us": min(per), "n": len(items)}


def receiver_costs(n: int = 5000) -> dict:
    """The slave's callback (operator's is the same code) per arrival, by outcome."""
    from ..runtime.node import PlayoutWorker

    ring = SampleAuth(bytes(range(32)))
    seal = ring.bind("bench", NONCE, "ms")
    now = [1000.0]
    out: dict[str, dict] = {}

    def worker() -> tuple[PlayoutWorker, _Session]:
        s = _Session()
        w = PlayoutWorker(s, "ms/rx", 1.0, expect=MasterSample, clock=lambda: now[0], auth=ring, Ts=0.05)
        w.bind(seal)
        return w, s

    def m(k: int, t: float, x: float = 0.0) -> bytes:
        return encode(MasterSample(seq=k, k=k, t_send=t, x_m=x, v_m=0.0, F_h=0.0, F_e_felt=0.0))

    cases = {
        "unsigned (forged, no envelope)": [_zs(m(k, now[0])) for k in range(1, n + 1)],
        "bad_mac (another run's nonce)": [_zs(ring.bind("bench", bytes(16), "ms").seal(m(k, now[0])))
                                          for k in range(1, n + 1)],
        "bad_mac (another key)": [_zs(SampleAuth(bytes(32)).bind("bench", NONCE, "ms").seal(m(k, now[0])))
                                  for k in range(1, n + 1)],
        "not_msgpack (sealed garbage)": [_zs(seal.seal(b"\xc1" * 60)) for _ in range(n)],
        "future_t_send (sealed)": [_zs(seal.seal(m(k, now[0] + 1e6))) for k in range(1, n + 1)],
        "out_of_window (sealed, future k)": [_zs(seal.seal(m(10**9 + k, now[0]))) for k in range(n)],
        "unexpected_type (sealed slave sample)": [_zs(seal.seal(encode(SlaveSample(k, k, now[0], 0, 0, 0, 0))))
                                                  for k in range(1, n + 1)],
    }
    dup = _zs(seal.seal(m(5, now[0] - 0.5)))
    cases["duplicate (a replayed genuine copy)"] = [dup] * n
    for name, items in cases.items():
        w, s = worker()
        if name.startswith("duplicate"):
            s.cb(dup)  # the genuine first copy
        out[name] = _per_call_us(s.cb, items)
        st = w.stats()
        out[name]["accepted"] = st["accepted"] - (1 if name.startswith("duplicate") else 0)
        out[name]["depth"] = st["depth"]
    # scale: genuine samples, each new k accepted (a fresh worker per batch: every k is new)
    per = []
    for _ in range(7):
        w, s = worker()
        items = [_zs(seal.seal(m(k, now[0] - 0.5))) for k in range(1, 61)]
        t0 = time.perf_counter()
        for it in items:
            s.cb(it)
        per.append((time.perf_counter() - t0) / len(items) * 1e6)
        assert w.stats()["accepted"] == 60
    out["accepted (genuine, for scale)"] = {"median_us": statistics.median(per), "best_us": min(per), "n": 60}
    return out


def channel_costs(n: int = 20_000) -> dict:
    """The channel's callback under a flood of valid-looking samples: with t_send 1000 s ahead
    (refused, `future_t_send`), and with plausible t_send (held until their release: the heap, its cap)."""
    from ...channel.emulator import Direction
    from ..core.impairments import ImpairmentConfig

    sess = _Session()
    node = types.SimpleNamespace(scen=types.SimpleNamespace(Ts=0.05), session=sess,
                                 keys=types.SimpleNamespace(clock=lambda role: f"clock/{role}"))
    out: dict[str, Any] = {}
    orig_start, orig_tracker = Direction._start, None
    from ...channel import emulator as em

    orig_tracker = em.ClockTracker
    em.ClockTracker = lambda *a, **k: types.SimpleNamespace(close=lambda: None)  # no clock service here
    Direction._start = lambda self, session, key, name: setattr(self, "cv", _NoLock())
    try:
        now = time.time()
        d = Direction(node, "ms", "ms/tx", "ms/rx", ImpairmentConfig(delay_s=1.0), 1, "operator")
        items = [_zs(encode(MasterSample(k, k, now + 1000.0, 0, 0, 0, 0))) for k in range(1, n + 1)]
        out["future_t_send (refused)"] = _per_call_us(d._on_sample, items, batches=3)
        out["future_t_send (refused)"]["heap"] = len(d.heap)
        d = Direction(node, "ms", "ms/tx", "ms/rx", ImpairmentConfig(delay_s=1.0), 1, "operator")
        items = [_zs(encode(MasterSample(k, k, time.time(), 0, 0, 0, 0))) for k in range(1, n + 1)]
        t0 = time.perf_counter()
        for it in items:
            d._on_sample(it)
        out["plausible t_send (held, then pending_full)"] = {
            "per_sample_us": (time.perf_counter() - t0) / n * 1e6, "n": n, "heap": len(d.heap), "cap": d.cap,
            "pending_full": d.refused["pending_full"]}
    finally:
        Direction._start = orig_start
        em.ClockTracker = orig_tracker
    return out


class _NoLock:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *a: object) -> None:
        return None

    def notify(self) -> None:
        return None


def run(n: int = 5000) -> dict:
    return {"receiver_us_per_arrival": receiver_costs(n), "channel": channel_costs(4 * n),
            "what": "per arrival, the processes' own callbacks with stand-ins for Zenoh (median/best over "
                    "batches); heap: copies the channel holds after the flood, cap its bound"}
