import os
import stat

import pytest
from teleop.shared.auth import BAD_MAC, UNSIGNED, AuthError, SampleAuth, keygen, peek
from teleop.shared.protocol import Decoder, MasterSample, encode

KEY = bytes(range(32))
S = MasterSample(seq=7, k=7, t_send=1.5, x_m=0.1, v_m=0.2, F_h=0.3, F_e_felt=0.4)


def test_seal_open_round_trip_and_peek():
    a = SampleAuth(KEY)
    sealed = a.seal(encode(S))
    assert sealed[:4] == b"TSG1" and len(sealed) == len(encode(S)) + 36
    assert a.open(sealed) == encode(S)
    assert peek(sealed) == encode(S) and peek(encode(S)) == encode(S)


@pytest.mark.parametrize("mutate", [
    lambda b: b[:-1] + bytes([b[-1] ^ 1]),      # payload altered
    lambda b: b[:10] + bytes([b[10] ^ 1]) + b[11:],  # tag altered
])
def test_tampering_is_detected(mutate):
    a = SampleAuth(KEY)
    with pytest.raises(AuthError) as e:
        a.open(mutate(a.seal(encode(S))))
    assert e.value.reason == BAD_MAC


def test_other_key_and_unsigned_are_refused():
    a, b = SampleAuth(KEY), SampleAuth(bytes(32))
    with pytest.raises(AuthError, match=BAD_MAC):
        a.open(b.seal(encode(S)))
    with pytest.raises(AuthError, match=UNSIGNED):
        a.open(encode(S))


def test_decoder_with_and_without_key():
    a = SampleAuth(KEY)
    strict = Decoder(a)
    assert strict(a.seal(encode(S))) == S
    assert strict(encode(S)) is None and strict(SampleAuth(bytes(32)).seal(encode(S))) is None
    assert dict(strict.rejected) == {UNSIGNED: 1, BAD_MAC: 1}
    relay = Decoder()  # the channel reads sealed samples without the key
    assert relay(a.seal(encode(S))) == S


def test_keygen_and_bad_keys(tmp_path):
    p = keygen(tmp_path / "k")
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    a = SampleAuth.from_file(p)
    assert a.open(a.seal(b"x")) == b"x"
    with pytest.raises(FileExistsError):
        keygen(p)
    (tmp_path / "short").write_text("abcd\n")
    with pytest.raises(ValueError, match="at least 32"):
        SampleAuth.from_file(tmp_path / "short")
    (tmp_path / "nothex").write_text("zz" * 40)
    with pytest.raises(ValueError, match="hex"):
        SampleAuth.from_file(tmp_path / "nothex")
