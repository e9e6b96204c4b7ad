"""Status messages (`teleop/<name>/status/<role>`, docs/protocol.md "Status messages"): sealed by the
roles that hold the sample key (operator and slave, direction "status", empty nonce), plain from the
keyless ones (channel, monitor); read with `StatusReader`, which refuses and counts what a sealed run
must not believe: a `ready` or a clock estimate forged without the key, a status put on another
role's key, a sealed status replayed from more than STATUS_WINDOW_S ago."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import msgpack

from ..core.auth import AuthError, SampleAuth, Seal, peek

# a sealed status whose `t` is further than this from the reader's clock is refused (`stale_status`):
# wide enough for hosts whose clocks differ by a few seconds (tests/test_multihost.py shifts one by
# 2.5 s), short against a replay of a capture (a fresh key per `teleop run` refuses older runs' anyway)
STATUS_WINDOW_S = 10.0
KEYLESS_ROLES = ("channel", "monitor")  # they hold no key: their status stays plain, as their ACL allows


def status_seal(auth: SampleAuth | None, session_name: str) -> Seal | None:
    return auth.bind(session_name, b"", "status") if auth is not None else None


def pack_status(seal: Seal | None, fields: dict[str, Any]) -> bytes:
    payload = msgpack.packb(fields, use_bin_type=True)
    return seal.seal(payload) if seal is not None else payload


class StatusReader:
    """read(sample) -> the status map, or None (refused, counted in `refused` by reason: `unsigned`,
    `bad_mac`, `stale_status`, `role_mismatch`, `not_map`, `unreadable`). Unsealed runs (auth None)
    read every map as before (sealed or not: the envelope is skipped unverified), and so does a
    sealed run from the keyless roles (only `not_map`, `unreadable` there)."""

    def __init__(self, auth: SampleAuth | None, session_name: str, clock: Callable[[], float] = time.time,
                 window_s: float = STATUS_WINDOW_S):
        self.seal = status_seal(auth, session_name)
        self.clock = clock
        self.window_s = window_s
        self.lock = threading.Lock()
        self.refused: dict[str, int] = {}

    def _refuse(self, why: str) -> None:
        with self.lock:
            self.refused[why] = self.refused.get(why, 0) + 1

    def read(self, sample: Any) -> dict | None:
        try:
            why, m = self._read(sample)
        except Exception:  # noqa: BLE001 - anyone may put there: counted, never raised into Zenoh
            why, m = "unreadable", None
        if why is not None:
            self._refuse(why)
            return None
        return m

    def _read(self, sample: Any) -> tuple[str | None, dict | None]:
        data = sample.payload.to_bytes()
        key_role = str(getattr(sample, "key_expr", "")).rsplit("/", 1)[-1] or None
        sealed = self.seal is not None and key_role not in KEYLESS_ROLES
        if sealed:
            try:
                data = self.seal.open(data)
            except AuthError as e:
                return e.reason, None
        m = msgpack.unpackb(data if sealed else peek(data), raw=False)
        if not isinstance(m, dict):
            return "not_map", None
        if sealed:
            if key_role is not None and m.get("role") != key_role:
                return "role_mismatch", None  # another role's status put on this key (sealed by a keyholder)
            t = m.get("t")
            if not isinstance(t, (int, float)) or not math.isfinite(t) or abs(t - self.clock()) > self.window_s:
                return "stale_status", None
        return None, m

    def counts(self) -> dict[str, int]:
        with self.lock:
            return dict(self.refused)
