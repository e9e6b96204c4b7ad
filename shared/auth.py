"""End-to-end authentication of samples (optional, pure): HMAC-SHA256 with a key shared by the
operator and the slave only.

Access control at the router decides *who* may put on a key, but the channel must be allowed to
put on `*/rx`, so a channel certificate alone could forge samples there. With a sample key the
operator and the slave seal what they send and check what they receive; the channel relays
sealed bytes it can read but cannot forge. Replays carry an old step index: the playout buffer
drops them as duplicates or stale.

Sealed payload: b"TSG1" + HMAC-SHA256(key, payload) (32 bytes) + payload (docs/protocol.md).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from pathlib import Path

MAGIC = b"TSG1"
TAG_LEN = 32
MIN_KEY_BYTES = 32

UNSIGNED = "unsigned"
BAD_MAC = "bad_mac"


class AuthError(ValueError):
    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def is_sealed(data: bytes) -> bool:
    return len(data) >= len(MAGIC) + TAG_LEN and data[: len(MAGIC)] == MAGIC


def peek(data: bytes) -> bytes:
    """The payload inside a sealed message, unverified (what the channel needs to read)."""
    return bytes(data[len(MAGIC) + TAG_LEN :]) if is_sealed(data) else bytes(data)


class SampleAuth:
    def __init__(self, key: bytes):
        if len(key) < MIN_KEY_BYTES:
            raise ValueError(f"sample key has {len(key)} bytes; use at least {MIN_KEY_BYTES} "
                             "(make one with `teleop keygen FILE`)")
        self._key = bytes(key)

    @classmethod
    def from_file(cls, path: str | Path) -> SampleAuth:
        path = Path(path)
        try:
            text = path.read_text().strip()
        except OSError as e:
            raise ValueError(f"sample key {path}: cannot read ({e.strerror})") from e
        try:
            key = bytes.fromhex(text)
        except ValueError:
            raise ValueError(f"sample key {path}: expected one line of hex (make one with `teleop keygen FILE`)") \
                from None
        return cls(key)

    def _tag(self, payload: bytes) -> bytes:
        return hmac.new(self._key, payload, hashlib.sha256).digest()

    def seal(self, payload: bytes) -> bytes:
        return MAGIC + self._tag(payload) + payload

    def open(self, data: bytes) -> bytes:
        """The verified payload; AuthError(unsigned | bad_mac) otherwise."""
        data = bytes(data)
        if not is_sealed(data):
            raise AuthError(UNSIGNED, "the sample carries no authentication tag")
        tag, payload = data[len(MAGIC) : len(MAGIC) + TAG_LEN], data[len(MAGIC) + TAG_LEN :]
        if not hmac.compare_digest(tag, self._tag(payload)):
            raise AuthError(BAD_MAC, "the authentication tag does not match (forged, altered or another key)")
        return payload


def keygen(path: str | Path) -> Path:
    """Write a new random key (hex) readable by its owner only."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch(mode=0o600, exist_ok=False)
    path.write_text(secrets.token_hex(MIN_KEY_BYTES) + "\n")
    return path
