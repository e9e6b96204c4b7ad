import hashlib
import hmac
import itertools
import os
import stat

import pytest
from teleop.shared.core.auth import (
    BAD_MAC,
    ENV_KEY,
    HEADER_LEN,
    UNSIGNED,
    AuthError,
    SampleAuth,
    binding,
    key_id,
    keygen,
    peek,
)
from teleop.shared.core.protocol import Decoder, MasterSample, encode

KEY = bytes(range(32))
NONCE = bytes(range(100, 116))
S = MasterSample(seq=7, k=7, t_send=1.5, x_m=0.1, v_m=0.2, F_h=0.3, F_e_felt=0.4)


def test_seal_open_round_trip_and_peek():
    a = SampleAuth(KEY).bind("demo", NONCE, "ms")
    sealed = a.seal(encode(S))
    assert sealed[:4] == b"TSG2" and len(sealed) == len(encode(S)) + HEADER_LEN == len(encode(S)) + 44
    assert sealed[4:12] == key_id(KEY) == hashlib.sha256(b"teleop/key-id" + KEY).digest()[:8]
    assert a.open(sealed) == encode(S)
    assert peek(sealed) == encode(S) and peek(encode(S)) == encode(S)


def test_tag_is_the_documented_hmac():
    """docs/protocol.md's formula, computed here independently of auth.py's helpers."""
    payload = encode(S)
    sealed = SampleAuth(KEY).bind("demo", NONCE, "ms").seal(payload)
    msg = (b"teleop/seal/2\x00" + bytes([4]) + b"demo" + bytes([16]) + NONCE + bytes([2]) + b"ms"
           + sealed[4:12] + payload)
    assert sealed[12:44] == hmac.new(KEY, msg, hashlib.sha256).digest()
    assert binding("demo", NONCE, "ms") == msg[: -len(payload) - 8]


@pytest.mark.parametrize("mutate", [
    lambda b: b[:-1] + bytes([b[-1] ^ 1]),      # payload altered
    lambda b: b[:20] + bytes([b[20] ^ 1]) + b[21:],  # tag altered
    lambda b: b[:5] + bytes([b[5] ^ 1]) + b[6:],  # key id altered
])
def test_tampering_is_detected(mutate):
    a = SampleAuth(KEY).bind("demo", NONCE, "ms")
    with pytest.raises(AuthError) as e:
        a.open(mutate(a.seal(encode(S))))
    assert e.value.reason == BAD_MAC


@pytest.mark.parametrize("other", [("demo2", NONCE, "ms"), ("demo", bytes(16), "ms"), ("demo", NONCE, "sm"),
                                   ("demo", NONCE, "ctl")])
def test_another_session_run_or_direction_does_not_verify(other):
    ring = SampleAuth(KEY)
    with pytest.raises(AuthError, match=BAD_MAC):
        ring.bind("demo", NONCE, "ms").open(ring.bind(*other).seal(encode(S)))


def test_other_key_unsigned_and_unbound_are_refused():
    a, b = SampleAuth(KEY).bind("d", NONCE, "ms"), SampleAuth(bytes(32)).bind("d", NONCE, "ms")
    with pytest.raises(AuthError, match=BAD_MAC):
        a.open(b.seal(encode(S)))
    with pytest.raises(AuthError, match=UNSIGNED):
        a.open(encode(S))
    with pytest.raises(AuthError, match=UNSIGNED):
        a.open(a.seal(encode(S))[:HEADER_LEN - 1])  # a truncated envelope is no envelope
    with pytest.raises(AuthError, match=BAD_MAC):  # before the start: nothing can verify
        SampleAuth(KEY).open(a.seal(encode(S)))


def test_key_ring_rotation_first_seals_all_open():
    """deploy/README.md's three steps: [old] -> [old, new] -> [new, old] -> [new]; at every step a host
    already moved and one not yet moved understand each other, both ways."""
    old, new = bytes(32), KEY
    steps = [SampleAuth([old]), SampleAuth([old, new]), SampleAuth([new, old]), SampleAuth([new])]
    for a, b in itertools.pairwise(steps):
        for sender, receiver in ((a, b), (b, a)):
            payload = sender.bind("d", NONCE, "sm").seal(encode(S))
            assert receiver.bind("d", NONCE, "sm").open(payload) == encode(S)
    with pytest.raises(AuthError, match=BAD_MAC):  # skipping a step breaks
        steps[3].bind("d", NONCE, "sm").open(steps[1].bind("d", NONCE, "sm").seal(encode(S)))


def test_decoder_with_and_without_key():
    a = SampleAuth(KEY).bind("d", NONCE, "ms")
    strict = Decoder(a)
    assert strict(a.seal(encode(S))) == S
    assert strict(encode(S)) is None and strict(SampleAuth(bytes(32)).bind("d", NONCE, "ms").seal(encode(S))) is None
    assert strict(b"x" * 5000) is None  # too_large before any tag is computed
    assert dict(strict.rejected) == {UNSIGNED: 1, BAD_MAC: 1, "too_large": 1}
    relay = Decoder()  # the channel reads sealed samples without the key
    assert relay(a.seal(encode(S))) == S


def test_env_hand_over(monkeypatch):
    ring = SampleAuth([KEY, bytes(32)])
    monkeypatch.setenv(ENV_KEY, ring.to_env())
    got = SampleAuth.from_env()
    assert got is not None and got.keys == ring.keys and ENV_KEY not in os.environ
    assert SampleAuth.from_env() is None


def test_keygen_and_bad_keys(tmp_path):
    p = keygen(tmp_path / "k")
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    a = SampleAuth.from_file(p).bind("d", NONCE, "ms")
    assert a.open(a.seal(b"x")) == b"x"
    with pytest.raises(FileExistsError):
        keygen(p)
    (tmp_path / "short").write_text("abcd\n")
    with pytest.raises(ValueError, match="at least 32"):
        SampleAuth.from_file(tmp_path / "short")
    (tmp_path / "nothex").write_text("zz" * 40)
    with pytest.raises(ValueError, match="hex"):
        SampleAuth.from_file(tmp_path / "nothex")
    (tmp_path / "ring").write_text(f"# new key first\n{KEY.hex()}\n{bytes(32).hex()}\n")
    assert SampleAuth.from_file(tmp_path / "ring").keys == [KEY, bytes(32)]


def test_sealed_golden_example_of_the_protocol_doc():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    header = doc.split("<!-- golden:sealed-header -->", 1)[1].split("```")[1].strip()
    m = MasterSample(seq=1, k=2, t_send=12.5, x_m=0.1, v_m=-0.2, F_h=1.5, F_e_felt=-0.25)
    sealed = SampleAuth(bytes(range(32))).bind("demo", bytes(range(16)), "ms").seal(encode(m))
    assert sealed[:44].hex() == header and sealed[44:] == encode(m) and len(sealed) == 126
