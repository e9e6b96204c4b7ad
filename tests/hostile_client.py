"""A hostile Zenoh client for live runs (issue 8), written from docs/protocol.md: it imports nothing
of the project (msgpack, hmac and zenoh only), so it also checks that the document is enough.

    python tests/hostile_client.py ATTACH.json ATTACKS.json REPORT.json [--key FILE]

ATTACH.json is what `teleop run` writes at its start (session_name, router_endpoint). ATTACKS.json
is a list of {"attack": NAME, "count": N, "rate": MSG_PER_S, ...}; REPORT.json gets, per attack,
what was put on which key and the reasons a receiver must give. The client waits until the slave's
status says it runs (step >= after_n), then attacks one after the other, and leaves before the end.

Attacks (the key ring from --key is needed by those marked *):
  forge          unsealed well-formed master samples on ms/rx: the current k with x + 5 cm, a near future
                 k, a far future t_send (thirds of count)                          -> unsigned
  flood_k        unsealed master samples with distinct future k on ms/rx             -> unsigned
  channel_flood  unsealed master samples with t_send 1000 s ahead on ms/tx           -> channel future_t_send
  dup_flood      copies of the newest genuine sealed sample seen on ms/tx, on ms/rx  -> duplicate or stale
  replay         sealed payloads captured in an earlier run (capture file), on ms/rx -> bad_mac
  foreign *      sealed with the right key for another session, another nonce, the sm direction -> bad_mac
  future *       sealed for this run: k = 10**9, t_send now + 100 s, t_send now - 1000 s
                                                      -> out_of_window, future_t_send, old_t_send
  ctl_stop       {"cmd": "stop"} unsealed, and one with a wrong nonce sealed *, on ctl -> not obeyed
  capture        (passive) keep the sealed payloads seen on ms/tx into "file" (and the sealed starts seen
                 on ctl into "ctl_file")
  forge_ready    `ready` with a clock estimate on status/slave and status/operator, unsigned and sealed
                 with the attacker's own key                         -> unsigned, bad_mac (status readers)
  replay_start   the sealed starts of an earlier run of this session ("file" from capture's ctl_file), on
                 ctl                                                 -> stale_start
  fuzz *         seeded malformed payloads by category on ms/tx, ms/rx, sm/rx, ctl, status/slave; those
                 on rx keys sealed for this run so they reach the decoder
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import random
import sys
import threading
import time
from pathlib import Path

import msgpack
import zenoh

MAGIC = b"TSG2"


# --- docs/protocol.md, "Sealed messages" ------------------------------------------------------------
def key_id(key: bytes) -> bytes:
    return hashlib.sha256(b"teleop/key-id" + key).digest()[:8]


def seal(key: bytes, session: str, nonce: bytes, direction: str, payload: bytes) -> bytes:
    kid = key_id(key)

    def lp(b: bytes) -> bytes:
        return bytes([len(b)]) + b

    msg = b"teleop/seal/2\x00" + lp(session.encode()) + lp(nonce) + lp(direction.encode()) + kid + payload
    return MAGIC + kid + hmac.new(key, msg, hashlib.sha256).digest() + payload


def master(seq: int, k: int, t: float, x: float = 0.0, xd: float = 0.0, fh: float = 0.0, fe: float = 0.0) -> bytes:
    return msgpack.packb({"v": 1, "type": "master", "seq": seq, "k": k, "t": float(t), "x": float(x),
                          "xd": float(xd), "fh": float(fh), "fe": float(fe)})


# --- the session ----------------------------------------------------------------------------------------
class Client:
    def __init__(self, attach: dict, key: bytes | None):
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("connect/endpoints", json.dumps([attach["router_endpoint"]]))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        self.s = zenoh.open(cfg)
        self.name = attach["session_name"]
        self.p = f"teleop/{self.name}"
        self.key = key
        self.lock = threading.Lock()
        self.n = -1  # the slave's last reported step
        self.nonce: bytes | None = None
        self.newest_ms: bytes | None = None
        self.captured: list[str] = []
        self.captured_ctl: list[str] = []  # the sealed starts seen on ctl (the last 20)
        self.subs = [self.s.declare_subscriber(f"{self.p}/status/slave", self._status),
                     self.s.declare_subscriber(f"{self.p}/ctl", self._ctl),
                     self.s.declare_subscriber(f"{self.p}/ms/tx", self._ms)]
        self.pubs: dict[str, object] = {}

    def _status(self, sample) -> None:
        try:
            b = sample.payload.to_bytes()  # sealed in sealed runs (read unverified: the client needs the step only)
            m = msgpack.unpackb(b[44:] if b[:4] == MAGIC else b)
            if m.get("state") == "running":
                with self.lock:
                    self.n = max(self.n, int(m["n"]))
        except Exception:  # noqa: BLE001, S110 - the fuzzer's own garbage lands here too
            pass

    def _ctl(self, sample) -> None:
        b = sample.payload.to_bytes()
        try:
            m = msgpack.unpackb(b[44:] if b[:4] == MAGIC else b)
            if m.get("cmd") == "start" and self.nonce is None:
                self.nonce = bytes(m["nonce"])
            if m.get("cmd") == "start" and b[:4] == MAGIC:
                with self.lock:
                    self.captured_ctl = (self.captured_ctl + [b.hex()])[-20:]
        except Exception:  # noqa: BLE001, S110
            pass

    def _ms(self, sample) -> None:
        b = sample.payload.to_bytes()
        if b[:4] == MAGIC:
            with self.lock:
                self.newest_ms = b
                if len(self.captured) < 100_000:
                    self.captured.append(b.hex())

    def wait_running(self, after_n: int, timeout: float = 60.0) -> None:
        t_end = time.time() + timeout
        while time.time() < t_end:
            with self.lock:
                if self.n >= after_n and self.nonce is not None:
                    return
            time.sleep(0.05)
        raise SystemExit(f"hostile_client: the run did not reach step {after_n} (n = {self.n}, nonce {self.nonce})")

    def put(self, key: str, payload: bytes) -> None:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.s.declare_publisher(f"{self.p}/{key}",
                                                            congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(payload)

    def sealed(self, direction: str, payload: bytes, session: str | None = None, nonce: bytes | None = None) -> bytes:
        assert self.key is not None, "this attack needs --key"
        return seal(self.key, session or self.name, self.nonce if nonce is None else nonce, direction, payload)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.s.close()


def paced(payloads, rate: float):
    """Yield the items at about `rate` per second (batches of 1 ms worth)."""
    t0 = time.perf_counter()
    for i, item in enumerate(payloads):
        if rate and i % max(1, int(rate / 1000)) == 0:
            lag = i / rate - (time.perf_counter() - t0)
            if lag > 0:
                time.sleep(lag)
        yield item


# --- attacks: each returns {"puts": {key: n}, "expect": {receiver: {reason: n}}} -------------------------
def a_forge(c: Client, a: dict) -> dict:
    n3 = a["count"] // 3
    out = []
    for i in range(n3):
        with c.lock:
            k = c.n + 1
        now = time.time()
        out += [master(k, k, now, x=0.05), master(k + 5, k + 5, now), master(k, k, now + 1e6)]
    for p in paced(out, a["rate"]):
        c.put("ms/rx", p)
    return {"puts": {"ms/rx": len(out)}, "expect": {"slave": {"unsigned": len(out)}}}


def a_flood_k(c: Client, a: dict) -> dict:
    with c.lock:
        k0 = c.n + 10
    now = time.time()
    for i in paced(range(a["count"]), a["rate"]):
        c.put("ms/rx", master(k0 + i, k0 + i, now))
    return {"puts": {"ms/rx": a["count"]}, "expect": {"slave": {"unsigned": a["count"]}}}


def a_channel_flood(c: Client, a: dict) -> dict:
    with c.lock:
        k0 = c.n
    now = time.time()
    for i in paced(range(a["count"]), a["rate"]):
        c.put("ms/tx", master(k0 + i, k0 + i, now + 1000.0))
    return {"puts": {"ms/tx": a["count"]}, "expect": {"channel_ms": {"future_t_send": a["count"]}}}


def a_dup_flood(c: Client, a: dict) -> dict:
    n = 0
    for _ in paced(range(a["count"]), a["rate"]):
        with c.lock:
            p = c.newest_ms
        if p is not None:
            c.put("ms/rx", p)
            n += 1
    return {"puts": {"ms/rx": n}, "expect": {"slave_copies": n}}


def a_replay(c: Client, a: dict) -> dict:
    caps = [bytes.fromhex(h) for h in json.loads(Path(a["file"]).read_text())]
    for p in paced(caps, a["rate"]):
        c.put("ms/rx", p)
    return {"puts": {"ms/rx": len(caps)}, "expect": {"slave": {"bad_mac": len(caps)}}}


def a_foreign(c: Client, a: dict) -> dict:
    n3 = a["count"] // 3
    out = []
    for _ in range(n3):
        with c.lock:
            k = c.n + 2
        p = master(k, k, time.time(), x=0.05)
        out += [c.sealed("ms", p, session=c.name + "x"), c.sealed("ms", p, nonce=bytes(16)), c.sealed("sm", p)]
    for p in paced(out, a["rate"]):
        c.put("ms/rx", p)
    return {"puts": {"ms/rx": len(out)}, "expect": {"slave": {"bad_mac": len(out)}}}


def a_future(c: Client, a: dict) -> dict:
    n3 = a["count"] // 3
    out = []
    for i in range(n3):
        with c.lock:
            k = c.n + 2
        now = time.time()
        out += [c.sealed("ms", master(10**9 + i, 10**9 + i, now)), c.sealed("ms", master(k, k, now + 100.0)),
                c.sealed("ms", master(k, k, now - 1000.0))]
    for p in paced(out, a["rate"]):
        c.put("ms/rx", p)
    return {"puts": {"ms/rx": len(out)},
            "expect": {"slave": {"out_of_window": n3, "future_t_send": n3, "old_t_send": n3}}}


def a_ctl_stop(c: Client, a: dict) -> dict:
    stop = msgpack.packb({"cmd": "stop"})
    out = [stop] * a["count"]
    if c.key is not None:
        out += [c.sealed("ctl", msgpack.packb({"cmd": "stop", "leader": "orchestrator", "nonce": bytes(16)}),
                         nonce=b"")] * a["count"]
    for p in paced(out, a["rate"]):
        c.put("ctl", p)
    return {"puts": {"ctl": len(out)}}


def a_capture(c: Client, a: dict) -> dict:
    time.sleep(a.get("seconds", 2.0))
    with c.lock:
        caps, ctl = list(c.captured), list(c.captured_ctl)
    Path(a["file"]).write_text(json.dumps(caps))
    if a.get("ctl_file"):
        Path(a["ctl_file"]).write_text(json.dumps(ctl))
    return {"captured": len(caps), "captured_ctl": len(ctl)}


def a_forge_ready(c: Client, a: dict) -> dict:
    """`ready` (and a clock estimate) on the operator's and the slave's status keys: unsigned, and sealed
    with a key of the attacker's own -> refused by a sealed run's readers (unsigned, bad_mac)."""
    own = bytes(range(7, 39))
    out = []
    for i in range(a["count"] // 4):
        for role in ("slave", "operator"):
            body = msgpack.packb({"role": role, "state": "ready", "t": time.time(), "clock_offset": 0.5,
                                  "clock_bound": 1e-6})
            out += [(f"status/{role}", body), (f"status/{role}", seal(own, c.name, b"", "status", body))]
    for key, p in paced(out, a["rate"]):
        c.put(key, p)
    n = len(out) // 4
    return {"puts": {"status/slave": 2 * n, "status/operator": 2 * n},
            "expect": {"orchestrator": {"unsigned": 2 * n, "bad_mac": 2 * n},
                       "operator_from_slave": {"unsigned": n, "bad_mac": n}}}


def a_replay_start(c: Client, a: dict) -> dict:
    """The sealed starts of an earlier run of this session (capture with ctl_file), put again on ctl:
    older than the start window -> stale_start at the operator and the slave."""
    caps = [bytes.fromhex(h) for h in json.loads(Path(a["file"]).read_text())]
    out = [caps[i % len(caps)] for i in range(a["count"])]
    for p in paced(out, a["rate"]):
        c.put("ctl", p)
    return {"puts": {"ctl": len(out)}, "expect": {"ctl": {"stale_start": len(out)}}}


# --- the fuzzer ---------------------------------------------------------------------------------------
CATEGORIES = ("random_bytes", "truncated", "wrong_type", "non_finite", "huge_int", "duplicate_key", "oversize",
              "deep_nesting", "container_key", "bad_version", "missing_field", "out_of_range")


def fuzz_payload(rng: random.Random, cat: str, k: int, now: float) -> bytes:
    base = {"v": 1, "type": "master", "seq": k, "k": k, "t": now, "x": 0.0, "xd": 0.0, "fh": 0.0, "fe": 0.0}
    fields = list(base)
    if cat == "random_bytes":
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 120)))
    if cat == "truncated":
        b = msgpack.packb(base)
        return b[: rng.randint(0, len(b) - 1)]
    if cat == "wrong_type":
        f = rng.choice(fields[2:])
        base[f] = rng.choice(["1", b"\x01", [1], {"a": 1}, None, True, 1.5 if f in ("seq", "k") else "x"])
        return msgpack.packb(base, use_bin_type=True)
    if cat == "non_finite":
        base[rng.choice(fields[4:])] = rng.choice([math.nan, math.inf, -math.inf])
        return msgpack.packb(base)
    if cat == "huge_int":
        f = rng.choice(fields[2:])
        base[f] = rng.choice([2**63, 2**64 - 1, -(2**63), 10**18 * rng.randint(10, 18)])
        return msgpack.packb(base)
    if cat == "duplicate_key":
        b = msgpack.packb(base)
        f = rng.choice(fields)
        extra = msgpack.packb(f) + msgpack.packb(base[f] if rng.random() < 0.5 else 7)
        return bytes([0x8A]) + b[1:] + extra  # 10 entries, one key twice
    if cat == "oversize":
        base["pad"] = "x" * rng.randint(4100, 6000)
        return msgpack.packb(base)
    if cat == "deep_nesting":
        depth = rng.randint(1020, 1100)  # arrays under an unknown key; with the top map, 1024 is the limit
        return bytes([0x8A]) + msgpack.packb(base)[1:] + b"\xa1z" + b"\x91" * depth + b"\x00"
    if cat == "container_key":
        return bytes([0x8A]) + msgpack.packb(base)[1:] + rng.choice([b"\x91\x01", b"\x81\x01\x02", b"\x90"]) + b"\x01"
    if cat == "bad_version":
        base["v"] = rng.choice([0, 2, "1", 1.0, True, None])
        return msgpack.packb(base)
    if cat == "missing_field":
        del base[rng.choice(fields)]
        return msgpack.packb(base)
    if cat == "out_of_range":
        f = rng.choice(fields[2:])
        base[f] = rng.choice([-1, 2.0**33, 1e4 + 1, 2e6, -5e3])
        if f in ("seq", "k") and isinstance(base[f], float):
            base[f] = -1
        return msgpack.packb(base)
    raise ValueError(cat)


def fuzz_items(seed: int, per: int, keys: list[str], k: int, now: float) -> list[tuple[str, str, bytes]]:
    """(key, category, payload), seeded; the test drops those its reference decoder accepts."""
    rng = random.Random(seed)
    items = [(key, cat, fuzz_payload(rng, cat, k, now)) for key in keys for cat in CATEGORIES for _ in range(per)]
    rng.shuffle(items)
    return items


def a_fuzz(c: Client, a: dict) -> dict:
    """Put the payloads of a["file"] ({key: [hex]}), those on rx keys sealed for this run so that they
    reach the decoder; the test predicts the receivers' reasons with its reference decoder."""
    items = [(key, bytes.fromhex(h)) for key, hs in json.loads(Path(a["file"]).read_text()).items() for h in hs]
    random.Random(a.get("seed", 1)).shuffle(items)
    puts: dict[str, int] = {}
    for key, p in paced(items, a["rate"]):
        if key in ("ms/rx", "sm/rx"):
            p = c.sealed(key[:2], p)
        c.put(key, p)
        puts[key] = puts.get(key, 0) + 1
    return {"puts": puts}


ATTACKS = {"forge": a_forge, "flood_k": a_flood_k, "channel_flood": a_channel_flood, "dup_flood": a_dup_flood,
           "replay": a_replay, "foreign": a_foreign, "future": a_future, "ctl_stop": a_ctl_stop,
           "capture": a_capture, "fuzz": a_fuzz, "forge_ready": a_forge_ready, "replay_start": a_replay_start}


def main(argv: list[str]) -> int:
    attach = json.loads(Path(argv[0]).read_text())
    attacks = json.loads(Path(argv[1]).read_text())
    key = None
    if "--key" in argv:
        key = bytes.fromhex(Path(argv[argv.index("--key") + 1]).read_text().split()[0])
    c = Client(attach, key)
    report = []
    try:
        c.wait_running(attacks[0].get("after_n", 20) if attacks else 20)
        for a in attacks:
            t0 = time.time()
            r = ATTACKS[a["attack"]](c, a)
            r.update(attack=a["attack"], seconds=time.time() - t0)
            report.append(r)
    finally:
        Path(argv[2]).write_text(json.dumps(report, indent=2))
        c.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
