import math
import threading
from collections import Counter

import msgpack
import numpy as np
import pytest
from teleop.shared.core import protocol as P
from teleop.shared.core.protocol import (
    SCHEMA_VERSION,
    DecodeError,
    Decoder,
    Keys,
    MasterSample,
    SlaveSample,
    decode,
    encode,
    to_map,
)

MASTER = MasterSample(seq=1, k=2, t_send=12.5, x_m=0.1, v_m=-0.2, F_h=1.5, F_e_felt=-0.25)
SLAVE = SlaveSample(seq=1, k=2, t_send=12.5, x_s=0.1, v_s=-0.2, F_e=1.5, u_s=-0.25)

# Golden vectors: changing them is a wire-format change (bump SCHEMA_VERSION, update docs/protocol.md).
MASTER_HEX = (
    "89a17601a474797065a66d6173746572a373657101a16b02a174cb4029000000000000a178cb3fb999999999999a"
    "a27864cbbfc999999999999aa26668cb3ff8000000000000a26665cbbfd0000000000000"
)
SLAVE_HEX = (
    "89a17601a474797065a5736c617665a373657101a16b02a174cb4029000000000000a178cb3fb999999999999a"
    "a27864cbbfc999999999999aa26665cb3ff8000000000000a175cbbfd0000000000000"
)


def pack(d: object) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def reason_of(payload: bytes) -> str:
    with pytest.raises(DecodeError) as ei:
        decode(payload)
    return ei.value.reason


# --- keys -------------------------------------------------------------------------------------------


def test_keys_scheme():
    k = Keys("lab-1_a")
    assert k.ms_tx == "teleop/lab-1_a/ms/tx"
    assert k.ms_rx == "teleop/lab-1_a/ms/rx"
    assert k.sm_tx == "teleop/lab-1_a/sm/tx"
    assert k.sm_rx == "teleop/lab-1_a/sm/rx"
    assert k.clock("slave") == "teleop/lab-1_a/clock/slave"
    assert k.status("channel") == "teleop/lab-1_a/status/channel"
    assert k.all == "teleop/lab-1_a/**"


def test_keys_direct_rx_equals_tx():
    k = Keys("s", direct=True)
    assert k.ms_rx == k.ms_tx and k.sm_rx == k.sm_tx


@pytest.mark.parametrize("name", ["", "a/b", "a b", "a*", "é", "x$", "**"])
def test_keys_bad_name(name):
    with pytest.raises(ValueError, match="letters, digits"):
        Keys(name)


def test_keys_bad_role():
    with pytest.raises(ValueError, match="role"):
        Keys("s").clock("a/b")


# --- round trip and golden bytes ----------------------------------------------------------------


@pytest.mark.parametrize("sample", [MASTER, SLAVE])
def test_round_trip(sample):
    assert decode(encode(sample)) == sample


def test_round_trip_extremes():
    s = MasterSample(seq=2**63 - 1, k=0, t_send=0.0, x_m=-1e3, v_m=1e4, F_h=-1e6, F_e_felt=5e-324)
    out = decode(encode(s))
    assert out == s and isinstance(out.x_m, float)


def test_golden_bytes_stable():
    assert encode(MASTER).hex() == MASTER_HEX
    assert encode(SLAVE).hex() == SLAVE_HEX
    assert decode(bytes.fromhex(MASTER_HEX)) == MASTER


def test_floats_are_float64_even_when_exactly_integral():
    s = MasterSample(seq=0, k=0, t_send=3, x_m=0, v_m=0, F_h=1, F_e_felt=0)  # ints given by the caller
    m = msgpack.unpackb(encode(s))
    raw = encode(s)
    assert raw.count(b"\xcb") == 5  # t, x, xd, fh, fe all float64
    assert all(isinstance(m[k], float) for k in ("t", "x", "xd", "fh", "fe"))


def test_wire_keys():
    assert list(msgpack.unpackb(encode(MASTER))) == ["v", "type", "seq", "k", "t", "x", "xd", "fh", "fe"]
    assert list(msgpack.unpackb(encode(SLAVE))) == ["v", "type", "seq", "k", "t", "x", "xd", "fe", "u"]


def test_accepts_memoryview_and_bytearray():
    b = encode(SLAVE)
    assert decode(memoryview(b)) == SLAVE
    assert decode(bytearray(b)) == SLAVE


def test_ints_accepted_for_floats_and_float32_accepted():
    d = to_map(MASTER) | {"x": 1, "t": 7}
    out = decode(pack(d))
    assert out.x_m == 1.0 and isinstance(out.x_m, float) and out.t_send == 7.0
    d32 = msgpack.packb(to_map(MASTER), use_single_float=True)
    assert decode(d32).F_h == 1.5


def test_extra_fields_ignored():
    d = to_map(SLAVE) | {"future": [1, 2, {"a": None}], 7: "int key"}
    assert decode(pack(d)) == SLAVE


def test_encode_refuses_invalid():
    with pytest.raises(ValueError, match="non_finite"):
        encode(MasterSample(seq=0, k=0, t_send=0.0, x_m=math.nan, v_m=0.0, F_h=0.0, F_e_felt=0.0))
    with pytest.raises(ValueError, match="out_of_range"):
        encode(SlaveSample(seq=-1, k=0, t_send=0.0, x_s=0.0, v_s=0.0, F_e=0.0, u_s=0.0))
    with pytest.raises(TypeError):
        encode({"v": 1})  # type: ignore[arg-type]


# --- rejections ------------------------------------------------------------------------------------


def mutated(**changes: object) -> bytes:
    d = to_map(MASTER)
    for k, v in changes.items():
        if v is DELETE:
            del d[k]
        else:
            d[k] = v
    return pack(d)


DELETE = object()


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\x00" * 4097, P.TOO_LARGE),
        (encode(MASTER) + b"\x00" * 4096, P.TOO_LARGE),
        (b"", P.NOT_MSGPACK),
        (b"\xc1", P.NOT_MSGPACK),  # never-used byte
        (encode(MASTER)[:-3], P.NOT_MSGPACK),  # truncated
        (encode(MASTER) + b"\x00", P.NOT_MSGPACK),  # trailing data
        (b"\xd4\xff\x00", P.NOT_MSGPACK),  # timestamp ext of invalid length
        (b"\x81\x91\x01\x02", P.NOT_MSGPACK),  # array used as a map key (unhashable)
        (b"\xdd\xff\xff\xff\xff", P.NOT_MSGPACK),  # array header claiming 4G elements
        (b"\x82\xa1v\x01\xa1v\x01", P.DUPLICATE_KEY),
        (pack([1, 2, 3]), P.NOT_MAP),
        (pack(3.0), P.NOT_MAP),
        (mutated(v=DELETE), P.BAD_VERSION),
        (mutated(v=2), P.BAD_VERSION),
        (mutated(v=True), P.BAD_VERSION),
        (mutated(v="1"), P.BAD_VERSION),
        (mutated(type=DELETE), P.UNKNOWN_TYPE),
        (mutated(type="operator"), P.UNKNOWN_TYPE),
        (mutated(type=b"master"), P.UNKNOWN_TYPE),
        (mutated(fh=DELETE), P.MISSING_FIELD),
        (mutated(seq=DELETE), P.MISSING_FIELD),
        (mutated(seq=True), P.WRONG_TYPE),
        (mutated(k=1.0), P.WRONG_TYPE),
        (mutated(x="0.1"), P.WRONG_TYPE),
        (mutated(x=False), P.WRONG_TYPE),
        (mutated(xd=None), P.WRONG_TYPE),
        (mutated(fe=[1.0]), P.WRONG_TYPE),
        (mutated(t=b"\x00"), P.WRONG_TYPE),
        (mutated(x=math.nan), P.NON_FINITE),
        (mutated(t=math.inf), P.NON_FINITE),
        (mutated(fh=-math.inf), P.NON_FINITE),
        (mutated(seq=-1), P.OUT_OF_RANGE),
        (mutated(k=2**63), P.OUT_OF_RANGE),
        (mutated(k=2**64 - 1), P.OUT_OF_RANGE),
        (mutated(t=-1e-9), P.OUT_OF_RANGE),
        (mutated(x=1000.001), P.OUT_OF_RANGE),
        (mutated(xd=-1.1e4), P.OUT_OF_RANGE),
        (mutated(fe=1e6 + 1), P.OUT_OF_RANGE),
        (mutated(fh=2**64 - 1), P.OUT_OF_RANGE),  # int where a float is expected, but too big
    ],
)
def test_rejections(payload, reason):
    assert reason_of(payload) == reason


def test_slave_rejection_uses_slave_schema():
    d = to_map(SLAVE)
    d["u"] = 2e6
    assert reason_of(pack(d)) == P.OUT_OF_RANGE
    del d["u"]
    assert reason_of(pack(d)) == P.MISSING_FIELD


def test_boundaries_are_inclusive():
    assert decode(mutated(x=1e3, xd=-1e4, fh=1e6, fe=-1e6, t=0.0)).x_m == 1e3


def test_every_reason_is_listed():
    assert len(set(P.REASONS)) == len(P.REASONS)


def test_decode_error_is_value_error():
    e = DecodeError(P.NOT_MAP, "list")
    assert isinstance(e, ValueError) and e.reason == "not_map" and "list" in str(e)


# --- Decoder -----------------------------------------------------------------------------------------


def test_decoder_counts():
    dec = Decoder()
    assert dec(encode(MASTER)) == MASTER
    assert dec(b"\xc1") is None
    assert dec(mutated(x=math.nan)) is None
    assert dec(mutated(x=math.nan)) is None
    assert dec("not bytes") is None
    assert dec.accepted == 1
    assert dec.rejected == {"not_msgpack": 2, "non_finite": 2}
    assert dec.rejected_total == 4
    assert dec.last_error is not None and dec.last_error.reason == "not_msgpack"
    assert dec.stats() == {"accepted": 1, "rejected": 4, "by_reason": {"not_msgpack": 2, "non_finite": 2}}


def test_decoder_reads_wait_for_an_update_in_progress():
    """The Zenoh callback counts while the loop reads: a read never sees half an update."""
    entered, release = threading.Event(), threading.Event()

    class SlowCounter(Counter):
        def __setitem__(self, key: str, value: int) -> None:  # the callback thread, preempted mid-update
            entered.set()
            release.wait(5)
            super().__setitem__(key, value)

    dec = Decoder()
    dec.rejected = SlowCounter()
    writer = threading.Thread(target=dec, args=(b"\xc1",))
    writer.start()
    assert entered.wait(5)
    got: list[tuple] = []
    reader = threading.Thread(target=lambda: got.append((dec.rejected_total, dec.reasons(), dec.stats())))
    reader.start()
    reader.join(0.2)
    assert reader.is_alive() and got == []  # blocked behind the update
    release.set()
    writer.join(5)
    reader.join(5)
    assert got == [(1, {"not_msgpack": 1}, {"accepted": 0, "rejected": 1, "by_reason": {"not_msgpack": 1}})]


def _random_value(rng: np.random.Generator, depth: int = 0) -> object:
    pick = rng.integers(0, 10 if depth < 2 else 7)
    if pick == 0:
        return int(rng.integers(-(2**63), 2**63 - 1))
    if pick == 1:
        return float(rng.choice([math.nan, math.inf, -math.inf, 0.0, 1e300, -1e-300, rng.normal() * 1e3]))
    if pick == 2:
        return bool(rng.integers(0, 2))
    if pick == 3:
        return None
    if pick == 4:
        return "".join(chr(int(c)) for c in rng.integers(32, 0x2FF, size=rng.integers(0, 6)))
    if pick == 5:
        return rng.bytes(int(rng.integers(0, 8)))
    if pick == 6:
        return int(rng.integers(0, 3))
    if pick == 7:
        return [_random_value(rng, depth + 1) for _ in range(rng.integers(0, 4))]
    if pick == 8:
        return {str(i): _random_value(rng, depth + 1) for i in range(rng.integers(0, 4))}
    return msgpack.ExtType(int(rng.integers(0, 128)), rng.bytes(int(rng.integers(0, 12))))


def test_fuzz_random_bytes_never_raise():
    rng = np.random.default_rng(1234)
    dec = Decoder()
    good = encode(MASTER)
    n = 20000
    for i in range(n):
        if i % 2:
            payload = rng.bytes(int(rng.integers(0, 200)))
        else:  # bit flips of a valid payload reach deeper into validation
            arr = np.frombuffer(good, dtype=np.uint8).copy()
            idx = rng.integers(0, len(arr), size=rng.integers(1, 4))
            arr[idx] ^= rng.integers(1, 256, size=len(idx), dtype=np.uint8)
            payload = arr.tobytes()
        dec(payload)
    assert dec.accepted + dec.rejected_total == n
    assert "internal" not in dec.rejected
    assert dec.rejected[P.NOT_MSGPACK] > 0 and len(dec.rejected) >= 4


def test_fuzz_random_maps_never_raise():
    rng = np.random.default_rng(99)
    dec = Decoder()
    base = to_map(MASTER)
    keys = list(base) + ["zz"]
    n = 20000
    for i in range(n):
        d = dict(base) if i % 3 else to_map(SLAVE)
        for _ in range(rng.integers(1, 3)):
            key = keys[rng.integers(0, len(keys))]
            if rng.random() < 0.2:
                d.pop(key, None)
            else:
                d[key] = _random_value(rng)
        result = dec(pack(d))
        assert result is None or isinstance(result, (MasterSample, SlaveSample))
    assert dec.accepted + dec.rejected_total == n
    assert "internal" not in dec.rejected
    assert dec.accepted > 0
    assert set(dec.rejected) <= set(P.REASONS)


def test_encoders_write_the_schema_version():
    for msg in (MASTER, SLAVE):
        assert msgpack.unpackb(encode(msg))["v"] == SCHEMA_VERSION


def _doc_golden(tag: str) -> str:
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    after = text.split(f"<!-- golden:{tag} -->", 1)[1]
    return after.split("```", 2)[1].strip()


def test_docs_examples_match_code():
    assert _doc_golden("master") == encode(MASTER).hex()
    slave = SlaveSample(seq=7, k=40, t_send=1702437123.25, x_s=0.05, v_s=0.0, F_e=-3.0, u_s=12.0)
    assert _doc_golden("slave") == encode(slave).hex()
