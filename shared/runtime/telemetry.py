"""Telemetry: what each control process tells the monitor (`teleop monitor`), over Zenoh.

The operator, channel and slave never do viewer work (no Rerun in their processes): once per
period they append one row of numbers to a `TelemetryBuffer`; every `every` rows (about 50 ms of
data, at most MAX_ROWS rows: 1 row at 20 Hz, 15 rows at 1 kHz) the rows become ONE msgpack message put on
``teleop/<name>/telemetry/<role>`` (docs/protocol.md, "Telemetry"). The put is fire-and-forget:
congestion control DROP and a low priority, so a slow or dead monitor costs the loop nothing but
the packing (a few tens of microseconds per message, `bench()`), never a wait.

Pure part: `pack`/`unpack` and `TelemetryBuffer` (no sockets, no clock). `TelemetryPublisher`
is the thin Zenoh wrapper the processes use.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack

TELEMETRY_VERSION = 1
MAX_TELEMETRY_BYTES = 1 << 20  # 1 kHz x 50 rows x 30 fields is ~15 kB; anything near 1 MB is garbage
ROLES = ("operator", "channel", "slave")

# field name in a telemetry row -> Rerun entity path the monitor logs it to (docs/rerun.md).
FIELDS: dict[str, dict[str, str]] = {
    "operator": {
        "x_m": "/positions/x_m", "F_h": "/forces/F_h", "F_e_felt": "/forces/F_e_felt",
        "sm_delay": "/network/sm/delay", "sm_depth": "/network/sm/buffer_depth",
        "sm_late": "/network/sm/late", "sm_lost": "/network/sm/lost",
        "sm_duplicates": "/network/sm/duplicates", "sm_rejected": "/network/sm/rejected",
        "state": "/supervisor/operator_state", "felt_gain": "/supervisor/felt_gain",
        "period_error_ms": "/timing/operator/period_error_ms", "missed": "/timing/operator/missed",
    },
    "slave": {
        "x_s": "/positions/x_s", "x_m_pred": "/positions/x_m_pred", "x_m_rx": "/positions/x_m_delayed",
        "F_e": "/forces/F_e", "u_s": "/control/u_s", "w": "/control/w", "dw": "/control/dw",
        "e": "/control/e",
        "ms_delay": "/network/ms/delay", "ms_depth": "/network/ms/buffer_depth",
        "ms_late": "/network/ms/late", "ms_lost": "/network/ms/lost",
        "ms_duplicates": "/network/ms/duplicates", "ms_rejected": "/network/ms/rejected",
        "state": "/supervisor/slave_state",
        "period_error_ms": "/timing/slave/period_error_ms", "missed": "/timing/slave/missed",
        "clock_offset": "/clock/offset", "clock_bound": "/clock/bound", "clock_skew_ppm": "/clock/skew_ppm",
    },
    "channel": {
        "ms_dropped": "/network/ms/channel_dropped", "ms_duplicated": "/network/ms/channel_duplicated",
        "sm_dropped": "/network/sm/channel_dropped", "sm_duplicated": "/network/sm/channel_duplicated",
        "forward_error_ms": "/timing/channel/period_error_ms",
    },
}


def telemetry_key(prefix: str, role: str) -> str:
    """``teleop/<name>/telemetry/<role>``; prefix is `Keys.prefix`."""
    return f"{prefix}/telemetry/{role}"


class TelemetryError(ValueError):
    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass
class Telemetry:
    """One decoded message: rows at steps ``k`` (ascending), ``cols[name][i]`` the value at k[i]
    (None: no value at that step), the events since the previous message, and ``done`` on the
    role's last message (with its ``final`` numbers)."""

    role: str
    Ts: float
    k: list[int]
    cols: dict[str, list[float | None]]
    events: list[dict] = field(default_factory=list)
    seq: int = 0
    done: bool = False
    final: dict = field(default_factory=dict)


def _num(v: Any) -> float | None:
    if v is None or isinstance(v, bool):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def pack(t: Telemetry) -> bytes:
    """msgpack map: v, type="telemetry", role, seq, Ts, k: [int], f: {name: [float|nil]}, ev: [map],
    and done/final on the last message. Non-finite values are written as nil."""
    msg: dict[str, Any] = {"v": TELEMETRY_VERSION, "type": "telemetry", "role": t.role, "seq": t.seq,
                           "Ts": t.Ts, "k": list(t.k), "f": {n: [_num(x) for x in c] for n, c in t.cols.items()},
                           "ev": list(t.events)}
    if t.done:
        msg["done"] = True
        msg["final"] = t.final
    return msgpack.packb(msg, use_bin_type=True)


def unpack(payload: bytes) -> Telemetry:
    """Decode and check one message; raises TelemetryError(reason) (the monitor counts and drops it)."""
    if len(payload) > MAX_TELEMETRY_BYTES:
        raise TelemetryError("too_large", f"{len(payload)} bytes")
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as e:  # noqa: BLE001 - any msgpack failure is one reason
        raise TelemetryError("not_msgpack", str(e)) from None
    if not isinstance(m, dict):
        raise TelemetryError("not_map")
    if m.get("v") != TELEMETRY_VERSION or isinstance(m.get("v"), bool):
        raise TelemetryError("bad_version", repr(m.get("v")))
    if m.get("type") != "telemetry" or m.get("role") not in ROLES:
        raise TelemetryError("unknown_type", f"type {m.get('type')!r}, role {m.get('role')!r}")
    k, f, ev, Ts = m.get("k"), m.get("f"), m.get("ev", []), m.get("Ts")
    if not isinstance(k, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in k):
        raise TelemetryError("wrong_type", "k must be a list of integers")
    if not isinstance(Ts, (int, float)) or isinstance(Ts, bool) or not Ts > 0:
        raise TelemetryError("wrong_type", "Ts must be a positive number")
    if not isinstance(f, dict) or not isinstance(ev, list) or not all(isinstance(e, dict) for e in ev):
        raise TelemetryError("wrong_type", "f must be a map, ev a list of maps")
    cols: dict[str, list[float | None]] = {}
    for name, col in f.items():
        if not isinstance(name, str) or not isinstance(col, list) or len(col) != len(k):
            raise TelemetryError("wrong_type", f"column {name!r}: a list of {len(k)} values")
        try:
            cols[name] = [_num(x) for x in col]
        except (TypeError, ValueError):
            raise TelemetryError("wrong_type", f"column {name!r}: numbers or nil") from None
    final = m.get("final") or {}
    return Telemetry(role=m["role"], Ts=float(Ts), k=k, cols=cols, events=ev, seq=int(m.get("seq") or 0),
                     done=bool(m.get("done")), final=final if isinstance(final, dict) else {})


class TelemetryBuffer:
    """Rows of one role, handed out as packed messages every ``every`` rows (pure; no clock).

    Column-wise: ``add`` appends each value to its column (a missing key is None at that step), so
    packing is one msgpack call with no Python loop over the values."""

    def __init__(self, role: str, Ts: float, every: int):
        if every < 1:
            raise ValueError("every must be >= 1")
        self.role, self.Ts, self.every = role, float(Ts), every
        self._k: list[int] = []
        self._cols: dict[str, list[Any]] = {}
        self._events: list[dict] = []
        self.seq = 0

    def add(self, n: int, row: Mapping[str, Any]) -> bytes | None:
        """Append row n; returns a message to put when ``every`` rows are buffered."""
        i = len(self._k)
        self._k.append(n)
        cols = self._cols
        for name, v in row.items():
            col = cols.get(name)
            if col is None:
                col = cols[name] = [None] * i
            elif len(col) < i:  # a column some rows lack (the clock every 10th): padded when next used
                col.extend([None] * (i - len(col)))
            col.append(v)
        return self.take() if i + 1 >= self.every else None

    def event(self, ev: Mapping[str, Any]) -> None:
        self._events.append({k: v for k, v in ev.items() if isinstance(v, (str, int, float, bool, type(None)))})

    def take(self, done: bool = False, final: Mapping[str, Any] | None = None) -> bytes | None:
        """The buffered rows and events as one message (None if there is nothing and not done)."""
        if not self._k and not self._events and not done:
            return None
        self.seq += 1
        n = len(self._k)
        for col in self._cols.values():  # the columns the last rows lacked
            if len(col) < n:
                col.extend([None] * (n - len(col)))
        msg: dict[str, Any] = {"v": TELEMETRY_VERSION, "type": "telemetry", "role": self.role, "seq": self.seq,
                               "Ts": self.Ts, "k": self._k, "f": self._cols, "ev": self._events}
        if done:
            msg["done"] = True
            msg["final"] = dict(final or {})
        out = msgpack.packb(msg, use_bin_type=True, default=_plain)
        self._k, self._cols, self._events = [], {}, []
        return out


def _plain(o: Any) -> Any:
    # numpy scalars (np.int64 is not an int); NaN/inf stay floats, read back as None
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"telemetry: cannot encode {type(o).__name__}")


# Rows per message at most: ~3 KB. With 30 or more rows (5.7 KB and up, a 1 kHz slave's 20 fields)
# the publishing processes stalled 10-28 ms around each of their first three telemetry messages
# once a monitor subscribed (lan-1khz: ticks 50-78, 100-117, 150-168 late; with 20 rows, 3.9 KB,
# never); measured with the monitor discarding everything, so it is the publishing side. The cause
# inside the Zenoh session is not identified; below the size, the first second of a 1 kHz run has
# no stall at all.
MAX_ROWS = 15


def every_for(Ts: float, target_s: float = 0.05, max_rows: int = MAX_ROWS) -> int:
    """Rows per message: one message about every target_s, and at most max_rows (1 at 20 Hz, 15 at
    1 kHz, one message about every 15 ms)."""
    return max(1, min(round(target_s / Ts), max_rows))




class TelemetryPublisher:
    """The processes' side: a `TelemetryBuffer` and a DROP, low-priority publisher. Never blocks:
    if the network or the monitor is slow, Zenoh drops the message (counted nowhere but the
    monitor's sequence gaps, `dropped_seq` in its summary)."""

    def __init__(self, session: Any, key: str, role: str, Ts: float, every: int | None = None):
        import zenoh

        self.buf = TelemetryBuffer(role, Ts, every or every_for(Ts))
        self.pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                             priority=zenoh.Priority.DATA_LOW)
        self.put_errors = 0

    def add(self, n: int, row: Mapping[str, float | None]) -> None:
        msg = self.buf.add(n, row)
        if msg is not None:
            self._put(msg)

    def events(self, evs: Iterable[Mapping[str, Any]]) -> None:
        for ev in evs:
            self.buf.event(ev)

    def _put(self, msg: bytes) -> None:
        try:
            self.pub.put(msg)
        except Exception:  # noqa: BLE001 - the session is closing; telemetry is best effort
            self.put_errors += 1

    def close(self, final: Mapping[str, Any] | None = None) -> None:
        """Send the rest with done=True (the monitor then knows the role ended) and undeclare."""
        msg = self.buf.take(done=True, final=final)
        if msg is not None:
            self._put(msg)
        with contextlib.suppress(Exception):  # the session is closing
            self.pub.undeclare()


def bench(rows: int = 50, fields: int = 20, n: int = 400) -> dict[str, float]:
    """Loop-thread cost of telemetry in microseconds: ``add`` that only buffers, and the packing of
    a full message of ``rows`` x ``fields`` (what a 1 kHz loop pays every 50 ms)."""
    import time

    names = [f"f{i}" for i in range(fields)]
    row = {nm: 0.123456789 * i for i, nm in enumerate(names)}
    buf = TelemetryBuffer("slave", 0.001, rows)
    add_us, pack_us, size = [], [], 0
    clock = time.perf_counter
    for i in range(n * rows):
        t0 = clock()
        msg = buf.add(i, row)
        dt = 1e6 * (clock() - t0)
        (pack_us if msg is not None else add_us).append(dt)
        if msg is not None:
            size = len(msg)
    add_us.sort()
    pack_us.sort()
    return {"rows": rows, "fields": fields, "bytes": size,
            "add_us_median": add_us[len(add_us) // 2] if add_us else 0.0, "pack_us_median": pack_us[len(pack_us) // 2],
            "pack_us_p99": pack_us[int(0.99 * len(pack_us))]}


if __name__ == "__main__":
    print(bench(), bench(rows=1))
