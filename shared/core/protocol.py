"""Wire protocol: Zenoh key expressions and the msgpack encoding of master/slave samples.

Pure module: no sockets, no clock. See docs/protocol.md for the language-neutral specification.
"""

from __future__ import annotations

import math
import re
import struct
import threading
from collections import Counter
from dataclasses import dataclass
from typing import Any, ClassVar

import msgpack

from .auth import HEADER_LEN, AuthError, SampleAuth, Seal, peek

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 4096

# Physical sanity bounds; a value outside them is a corrupt or hostile sample, not a state.
MAX_ABS_POSITION = 1e3  # m
MAX_ABS_VELOCITY = 1e4  # m/s
MAX_ABS_FORCE = 1e6  # N
MAX_INDEX = 2**63  # exclusive bound for seq and k (fits a signed 64-bit integer)
MAX_TIME = 2.0**32  # s, inclusive upper bound of t (year 2106 as a Unix time)
MAX_DEPTH = 1024  # nested arrays/maps msgpack-python's unpacker accepts; deeper is not_msgpack
MAX_EXT = 8  # a controller's extras per sample at most (controllers/base.py)
MAX_ABS_EXT = 1e6  # bound of every extra (waves in sqrt(W), energies in J, forces in N)

_NAME_RE = re.compile(r"[A-Za-z0-9_-]+")


def _check_name(what: str, value: str) -> None:
    if not isinstance(value, str) or not _NAME_RE.fullmatch(value):
        raise ValueError(
            f"{what} {value!r} is invalid: use only letters, digits, '_' and '-' (at least one character)"
        )


@dataclass(frozen=True)
class Keys:
    """Zenoh key expressions of one session.

    direct=True means no channel process runs: the rx keys equal the tx keys, so each side
    subscribes straight to the other side's publications.
    """

    name: str
    direct: bool = False

    ROOT: ClassVar[str] = "teleop"

    def __post_init__(self) -> None:
        _check_name("session name", self.name)

    @property
    def prefix(self) -> str:
        return f"{self.ROOT}/{self.name}"

    @property
    def all(self) -> str:
        """Wildcard matching every key of the session (for recorders and monitors)."""
        return f"{self.prefix}/**"

    @property
    def ms_tx(self) -> str:
        return f"{self.prefix}/ms/tx"

    @property
    def ms_rx(self) -> str:
        return self.ms_tx if self.direct else f"{self.prefix}/ms/rx"

    @property
    def sm_tx(self) -> str:
        return f"{self.prefix}/sm/tx"

    @property
    def sm_rx(self) -> str:
        return self.sm_tx if self.direct else f"{self.prefix}/sm/rx"

    def clock(self, role: str) -> str:
        _check_name("role", role)
        return f"{self.prefix}/clock/{role}"

    def status(self, role: str) -> str:
        _check_name("role", role)
        return f"{self.prefix}/status/{role}"


@dataclass(frozen=True, slots=True)
class MasterSample:
    """Operator -> slave. State of the master at the operator's step k."""

    seq: int  # per-sender message counter
    k: int  # operator step index of the state carried
    t_send: float  # operator clock when the message was created [s]
    x_m: float  # master position [m]
    v_m: float  # master velocity [m/s]
    F_h: float  # operator force over the step that produced x_m(k) [N]
    F_e_felt: float  # environment force felt by the operator over that step [N]
    ext: tuple[float, ...] = ()  # the controller's extras (controllers/base.py), key "ext", absent when ()


@dataclass(frozen=True, slots=True)
class SlaveSample:
    """Slave -> operator. State of the slave at the slave's step k."""

    seq: int
    k: int
    t_send: float  # slave clock when the message was created [s]
    x_s: float  # slave position [m]
    v_s: float  # slave velocity [m/s]
    F_e: float  # environment force on the slave [N]
    u_s: float  # control applied over the step that produced x_s(k) [N]
    ext: tuple[float, ...] = ()  # the controller's extras (controllers/base.py), key "ext", absent when ()


Sample = MasterSample | SlaveSample

# Field kinds drive both range checks and the documentation table.
_INDEX, _TIME, _POS, _VEL, _FORCE = "index", "time", "position", "velocity", "force"
_BOUNDS = {_POS: MAX_ABS_POSITION, _VEL: MAX_ABS_VELOCITY, _FORCE: MAX_ABS_FORCE}


@dataclass(frozen=True)
class _Field:
    attr: str  # dataclass attribute
    key: str  # msgpack map key
    kind: str


_COMMON = (_Field("seq", "seq", _INDEX), _Field("k", "k", _INDEX), _Field("t_send", "t", _TIME))
SCHEMAS: dict[str, tuple[type, tuple[_Field, ...]]] = {
    "master": (
        MasterSample,
        _COMMON
        + (
            _Field("x_m", "x", _POS),
            _Field("v_m", "xd", _VEL),
            _Field("F_h", "fh", _FORCE),
            _Field("F_e_felt", "fe", _FORCE),
        ),
    ),
    "slave": (
        SlaveSample,
        _COMMON
        + (
            _Field("x_s", "x", _POS),
            _Field("v_s", "xd", _VEL),
            _Field("F_e", "fe", _FORCE),
            _Field("u_s", "u", _FORCE),
        ),
    ),
}
_TYPE_OF = {cls: name for name, (cls, _) in SCHEMAS.items()}

# Rejection reasons (stable strings: they appear in counters and logs).
TOO_LARGE = "too_large"
NOT_MSGPACK = "not_msgpack"
DUPLICATE_KEY = "duplicate_key"
NOT_MAP = "not_map"
BAD_VERSION = "bad_version"
UNKNOWN_TYPE = "unknown_type"
MISSING_FIELD = "missing_field"
WRONG_TYPE = "wrong_type"
NON_FINITE = "non_finite"
OUT_OF_RANGE = "out_of_range"
REASONS = (
    TOO_LARGE,
    NOT_MSGPACK,
    DUPLICATE_KEY,
    NOT_MAP,
    BAD_VERSION,
    UNKNOWN_TYPE,
    MISSING_FIELD,
    WRONG_TYPE,
    NON_FINITE,
    OUT_OF_RANGE,
)


class DecodeError(ValueError):
    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_value(f: _Field, v: Any) -> int | float:
    """Return the validated value or raise DecodeError. Shared by encode and decode."""
    # fast path, the values of every genuine sample: a float in range (NaN fails every comparison,
    # inf the bound) or an int index; anything else takes the full checks below, which say why
    t, kind = type(v), f.kind
    if t is float:
        if kind == _TIME:
            if 0.0 <= v <= MAX_TIME:
                return v
        elif kind != _INDEX and -_BOUNDS[kind] <= v <= _BOUNDS[kind]:
            return v
    elif t is int and kind == _INDEX and 0 <= v < MAX_INDEX:
        return v
    if f.kind == _INDEX:
        if not _is_int(v):
            raise DecodeError(WRONG_TYPE, f"{f.key} must be an integer, got {type(v).__name__}")
        if not 0 <= v < MAX_INDEX:
            raise DecodeError(OUT_OF_RANGE, f"{f.key}={v} not in [0, 2**63)")
        return int(v)
    if not (_is_int(v) or isinstance(v, float)):
        raise DecodeError(WRONG_TYPE, f"{f.key} must be a number, got {type(v).__name__}")
    try:
        x = float(v)
    except OverflowError:  # int too large for float64
        raise DecodeError(OUT_OF_RANGE, f"{f.key} does not fit a float64") from None
    if not math.isfinite(x):
        raise DecodeError(NON_FINITE, f"{f.key}={x}")
    if f.kind == _TIME:
        if not 0.0 <= x <= MAX_TIME:
            raise DecodeError(OUT_OF_RANGE, f"{f.key}={x} not in [0, 2**32]")
    elif abs(x) > _BOUNDS[f.kind]:
        raise DecodeError(OUT_OF_RANGE, f"|{f.key}|={abs(x)} > {_BOUNDS[f.kind]:g}")
    return x


def to_map(sample: Sample) -> dict[str, Any]:
    """The msgpack map of a sample (validated); key order is the documented wire order."""
    type_name = _TYPE_OF.get(type(sample))
    if type_name is None:
        raise TypeError(f"cannot encode {type(sample).__name__}")
    out: dict[str, Any] = {"v": SCHEMA_VERSION, "type": type_name}
    try:
        for f in SCHEMAS[type_name][1]:
            out[f.key] = _check_value(f, getattr(sample, f.attr))
        if sample.ext:
            out["ext"] = _check_ext(list(sample.ext))
    except DecodeError as e:
        raise ValueError(f"cannot encode {type_name} sample: {e}") from None
    return out


def _check_ext(v: Any) -> tuple[float, ...]:
    """The extras: an array of at most MAX_EXT finite numbers within MAX_ABS_EXT."""
    if not isinstance(v, list | tuple):
        raise DecodeError(WRONG_TYPE, f"ext must be an array, got {type(v).__name__}")
    if len(v) > MAX_EXT:
        raise DecodeError(OUT_OF_RANGE, f"ext has {len(v)} values > {MAX_EXT}")
    out = []
    for i, x in enumerate(v):
        if not (_is_int(x) or isinstance(x, float)):
            raise DecodeError(WRONG_TYPE, f"ext[{i}] must be a number, got {type(x).__name__}")
        try:
            x = float(x)
        except OverflowError:
            raise DecodeError(OUT_OF_RANGE, f"ext[{i}] does not fit a float64") from None
        if not math.isfinite(x):
            raise DecodeError(NON_FINITE, f"ext[{i}]={x}")
        if abs(x) > MAX_ABS_EXT:
            raise DecodeError(OUT_OF_RANGE, f"|ext[{i}]|={abs(x)} > {MAX_ABS_EXT:g}")
        out.append(x)
    return tuple(out)


def encode(sample: Sample) -> bytes:
    """Encode a sample. Raises ValueError for values the receiver would reject (NaN, out of range)."""
    # Floats are always float64: use_single_float=False is msgpack's default, stated for clarity.
    return msgpack.packb(to_map(sample), use_bin_type=True, use_single_float=False)


class _Map(dict):
    """A decoded msgpack map: its str keys only (the only ones read)."""


_SCALAR_KEYS = (type(None), bool, int, float, str, bytes, msgpack.ExtType, msgpack.Timestamp)
_CONTAINER_KEY, _DUP = 1, 2


def _key_id(k: Any) -> tuple:
    """Identity of a map key in msgpack terms (docs/protocol.md): type family, then value. Integers
    of any width compare by value, floats (float32 widened) by their float64 bits, so 1, true and
    1.0 are three keys and two NaN keys with the same bits are one."""
    if isinstance(k, float):
        return (float, struct.pack(">d", k))
    if isinstance(k, msgpack.Timestamp):
        return (msgpack.ExtType, -1, k.to_bytes())
    return (type(k), k)


def _map_hook(flags: list[int]) -> Any:
    """object_pairs_hook for one decode: every map at any depth. It only flags a container key or a
    repeated key; decode() raises after the parse, so a parse error always comes first."""

    def hook(pairs: list[tuple[Any, Any]]) -> _Map:
        if all(type(k) is str for k, _ in pairs):  # the common case: str keys only
            m = _Map(pairs)
            if len(m) != len(pairs):
                flags.append(_DUP)
            return m
        if not all(isinstance(k, _SCALAR_KEYS) for k, _ in pairs):
            flags.append(_CONTAINER_KEY)
            return _Map()
        if len({_key_id(k) for k, _ in pairs}) != len(pairs):
            flags.append(_DUP)
        return _Map((k, v) for k, v in pairs if type(k) is str)

    return hook


def decode(payload: bytes | bytearray | memoryview) -> Sample:
    """Decode and validate one payload. Raises DecodeError(reason) on any problem.

    Checks in the order of docs/protocol.md's table; the fields one at a time in table order, each
    field's checks (missing, type, finite, range) before the next field's.
    Unknown extra keys are ignored (forward compatibility within one schema version).
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(TOO_LARGE, f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    flags: list[int] = []
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False, object_pairs_hook=_map_hook(flags),
                              timestamp=0)
    except (ValueError, TypeError, OverflowError, RecursionError, msgpack.UnpackException) as e:
        # ExtraData/FormatError/StackError and invalid UTF-8 are ValueErrors
        raise DecodeError(NOT_MSGPACK, type(e).__name__) from None
    if flags:  # a container key anywhere is not_msgpack, before any duplicate
        if _CONTAINER_KEY in flags:
            raise DecodeError(NOT_MSGPACK, "an array or map is used as a map key")
        raise DecodeError(DUPLICATE_KEY)
    if not isinstance(obj, _Map):
        raise DecodeError(NOT_MAP, type(obj).__name__)
    if "v" not in obj:
        raise DecodeError(BAD_VERSION, "missing 'v'")
    version = obj["v"]
    if not _is_int(version) or version != SCHEMA_VERSION:
        raise DecodeError(BAD_VERSION, f"v={version!r}, expected {SCHEMA_VERSION}")
    type_name = obj.get("type")
    if not isinstance(type_name, str) or type_name not in SCHEMAS:
        raise DecodeError(UNKNOWN_TYPE, repr(type_name))
    cls, schema = SCHEMAS[type_name]
    values = {}
    for f in schema:
        if f.key not in obj:
            raise DecodeError(MISSING_FIELD, f.key)
        values[f.attr] = _check_value(f, obj[f.key])
    if "ext" in obj:
        values["ext"] = _check_ext(obj["ext"])
    return cls(**values)


class Decoder:
    """Counting wrapper around decode() for the processes: never raises, returns None on reject.

    With `auth` (shared/core/auth.py: a Seal bound to the run, or an unbound SampleAuth that refuses
    everything) only sealed samples with a valid tag are accepted (rejects: `unsigned`, `bad_mac`);
    without it an envelope is skipped unverified (the channel, and --insecure receivers).
    A message longer than MAX_PAYLOAD_BYTES + the 44-byte envelope header is `too_large` first,
    keyed or not, before any tag is computed.

    Thread-safe counters: a Zenoh callback decodes while a loop thread reads the counts, so every
    update and every read of them holds the decoder's lock (only the counting, never the decode)."""

    def __init__(self, auth: SampleAuth | Seal | None = None) -> None:
        self.auth = auth
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self.last_error: DecodeError | None = None
        self._lock = threading.Lock()

    def __call__(self, payload: Any) -> Sample | None:
        return self.decode(payload)

    def decode(self, payload: Any) -> Sample | None:
        try:
            if not isinstance(payload, (bytes, bytearray, memoryview)):
                raise DecodeError(NOT_MSGPACK, f"payload is {type(payload).__name__}, not bytes")
            if len(payload) > MAX_PAYLOAD_BYTES + HEADER_LEN:
                raise DecodeError(TOO_LARGE, f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES + HEADER_LEN}")
            if self.auth is not None:
                try:
                    payload = self.auth.open(payload)
                except AuthError as e:
                    raise DecodeError(e.reason, str(e)) from None
            else:
                payload = peek(payload)
            sample = decode(payload)
        except DecodeError as e:
            self._reject(e)
            return None
        except Exception as e:  # noqa: BLE001 - a dropped sample is always better than a dead process
            self._reject(DecodeError("internal", repr(e)))
            return None
        with self._lock:
            self.accepted += 1
        return sample

    def count(self, reason: str) -> None:
        """Count one more refusal for `reason` without decoding (an exact copy of a payload already
        refused for it: shared/core/playout.py RecentCopies)."""
        with self._lock:
            self.rejected[reason] += 1

    def _reject(self, e: DecodeError) -> None:
        with self._lock:
            self.rejected[e.reason] += 1
            self.last_error = e

    @property
    def rejected_total(self) -> int:
        with self._lock:
            return sum(self.rejected.values())

    def reasons(self) -> dict[str, int]:
        """A copy of the rejects by reason (iterating `rejected` itself races with the callback)."""
        with self._lock:
            return dict(self.rejected)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"accepted": self.accepted, "rejected": sum(self.rejected.values()),
                    "by_reason": dict(self.rejected)}

