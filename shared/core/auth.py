"""End-to-end authentication of samples and control messages (pure): HMAC-SHA256 with a key held
by the operator, the slave and the leader only (docs/protocol.md, "Sealed messages").

Access control at the router decides *who* may put on a key, but the channel must be allowed to
put on `*/rx`, so a channel certificate alone could forge samples there. The operator and the slave
seal what they send and check what they receive; the channel relays sealed bytes it can read but
cannot forge.

Envelope: b"TSG2" || key_id (8 bytes) || tag (32 bytes) || payload, with

    tag = HMAC-SHA256(key, b"teleop/seal/2" || 0x00 || u8 len(session) || session || u8 len(nonce)
                           || nonce || u8 len(direction) || direction || key_id || payload)

The tag binds the session name, the run's nonce (16 random bytes the leader puts in the start
message), the direction ("ms", "sm", or "ctl" and "status" with an empty nonce) and the key id, so a sample of
another run, session or direction does not verify (`bad_mac`) even under the same key: a capture
replayed into a later run is refused before it reaches the playout buffer and marks no step seen.

Keys: a key file holds one or more lines of hex (>= 32 bytes each). The first line seals, every line
opens (rotation without downtime, deploy/README.md). key_id = SHA-256(b"teleop/key-id" || key)[:8].
`teleop run` makes a fresh key per run and hands it to its children in the environment variable
TELEOP_SAMPLE_KEY (hex; never on a command line, so `ps` does not show it).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from pathlib import Path

MAGIC = b"TSG2"
KEY_ID_LEN = 8
TAG_LEN = 32
HEADER_LEN = len(MAGIC) + KEY_ID_LEN + TAG_LEN  # 44 bytes in front of the payload
MIN_KEY_BYTES = 32
NONCE_LEN = 16
DOMAIN = b"teleop/seal/2\x00"
ENV_KEY = "TELEOP_SAMPLE_KEY"  # hex key(s), ',' separated; how `teleop run` hands its run key over

UNSIGNED = "unsigned"  # no envelope (or a truncated one) where a sealed message is required
BAD_MAC = "bad_mac"    # envelope present, tag does not verify for this run/session/direction/key
DIRECTIONS = ("ms", "sm", "ctl", "status", "netctl")  # netctl: the console's live network changes


class AuthError(ValueError):
    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def is_sealed(data: bytes) -> bool:
    """A well-formed envelope: the magic and at least the full header."""
    return len(data) >= HEADER_LEN and bytes(data[: len(MAGIC)]) == MAGIC


def peek(data: bytes) -> bytes:
    """The payload inside an envelope, unverified (what a keyless receiver, the channel, reads).
    Anything without a well-formed envelope is returned whole (and then fails to decode if it is
    not a plain message)."""
    return bytes(data[HEADER_LEN:]) if is_sealed(data) else bytes(data)


def key_id(key: bytes) -> bytes:
    return hashlib.sha256(b"teleop/key-id" + bytes(key)).digest()[:KEY_ID_LEN]


def _lp(b: bytes) -> bytes:
    if len(b) > 255:
        raise ValueError(f"binding field too long ({len(b)} bytes)")
    return bytes([len(b)]) + b


def binding(session: str, nonce: bytes, direction: str) -> bytes:
    """The context bytes the tag covers besides key id and payload."""
    if direction not in DIRECTIONS:
        raise ValueError(f"direction {direction!r} not in {DIRECTIONS}")
    return DOMAIN + _lp(session.encode()) + _lp(bytes(nonce)) + _lp(direction.encode())


def _parse_keys(text: str, where: str) -> list[bytes]:
    keys = []
    for i, line in enumerate(t.strip() for t in text.replace(",", "\n").splitlines()):
        if not line or line.startswith("#"):
            continue
        try:
            keys.append(bytes.fromhex(line))
        except ValueError:
            raise ValueError(f"sample key {where}: line {i + 1} is not hex (make a key with `teleop keygen FILE`)") \
                from None
    if not keys:
        raise ValueError(f"sample key {where}: no key in it (make one with `teleop keygen FILE`)")
    return keys


class SampleAuth:
    """A key ring: keys[0] seals, every key opens. Unbound (no run yet), it seals nothing and opens
    nothing (`bad_mac`: no sample can belong to a run this process has not joined); bind() gives the
    Seal of one session, run nonce and direction."""

    def __init__(self, key: bytes | list[bytes]):
        keys = [bytes(key)] if isinstance(key, (bytes, bytearray)) else [bytes(k) for k in key]
        if not keys:
            raise ValueError("sample key ring is empty")
        for k in keys:
            if len(k) < MIN_KEY_BYTES:
                raise ValueError(f"sample key has {len(k)} bytes; use at least {MIN_KEY_BYTES} "
                                 "(make one with `teleop keygen FILE`)")
        self.keys = keys
        self.by_id = {key_id(k): k for k in keys}
        self.key_id = key_id(keys[0])

    @classmethod
    def from_file(cls, path: str | Path) -> SampleAuth:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise ValueError(f"sample key {path}: cannot read ({e.strerror})") from e
        return cls(_parse_keys(text, str(path)))

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None, pop: bool = True) -> SampleAuth | None:
        """The ring in TELEOP_SAMPLE_KEY, removed from the environment (children of this process
        do not inherit it); None when unset."""
        env = os.environ if environ is None else environ
        text = env.pop(ENV_KEY, None) if pop else env.get(ENV_KEY)
        return None if not text else cls(_parse_keys(text, f"${ENV_KEY}"))

    @classmethod
    def generate(cls) -> SampleAuth:
        return cls(secrets.token_bytes(MIN_KEY_BYTES))

    def to_env(self) -> str:
        return ",".join(k.hex() for k in self.keys)

    def bind(self, session: str, nonce: bytes, direction: str) -> Seal:
        return Seal(self, binding(session, nonce, direction))

    def open(self, data: bytes) -> bytes:
        _split(data)
        raise AuthError(BAD_MAC, "no run joined yet (no start message): nothing can verify")


def _split(data: bytes) -> tuple[bytes, bytes, bytes]:
    data = bytes(data)
    if not is_sealed(data):
        raise AuthError(UNSIGNED, "the message carries no TSG2 envelope")
    return (data[len(MAGIC) : len(MAGIC) + KEY_ID_LEN], data[len(MAGIC) + KEY_ID_LEN : HEADER_LEN],
            data[HEADER_LEN:])


class Seal:
    """Seal and open the messages of one (session, nonce, direction)."""

    __slots__ = ("_bind", "_ring")

    def __init__(self, ring: SampleAuth, bind: bytes):
        self._ring, self._bind = ring, bind

    @property
    def key_id(self) -> bytes:
        return self._ring.key_id

    def _tag(self, key: bytes, kid: bytes, payload: bytes) -> bytes:
        return hmac.new(key, self._bind + kid + payload, hashlib.sha256).digest()

    def seal(self, payload: bytes) -> bytes:
        kid = self._ring.key_id
        return MAGIC + kid + self._tag(self._ring.keys[0], kid, payload) + payload

    def open(self, data: bytes) -> bytes:
        """The verified payload; AuthError(unsigned | bad_mac) otherwise."""
        kid, tag, payload = _split(data)
        key = self._ring.by_id.get(kid)
        if key is None:
            raise AuthError(BAD_MAC, f"unknown key id {kid.hex()}")
        if not hmac.compare_digest(tag, self._tag(key, kid, payload)):
            raise AuthError(BAD_MAC, "the tag does not verify (forged, altered, another run, session, "
                                     "direction or key)")
        return payload


def keygen(path: str | Path) -> Path:
    """Write a new random key (hex) readable by its owner only."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch(mode=0o600, exist_ok=False)
    path.write_text(secrets.token_hex(MIN_KEY_BYTES) + "\n")
    return path
